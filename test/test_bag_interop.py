"""Bags nobody on this project wrote: every writer a ROS user has, damaged files, odd topics.

Bags come from rosbags (MCAP and sqlite3, metadata versions 8 and 9), the `mcap` library's
Writer (zstd, lz4, none, unchunked), mcap_ros2's writer and the rosbag2 fixture; the estimates
are checked against the core Kalman filter run in the test on the same data. Each defect of
issue 15 has a test here that failed on the hand-written container (commit e6ece45).
"""

import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, HealthCheck, settings, strategies as st

from rs_estimator.bag.bag import BagReader
from rs_estimator.bag.mcap_io import BagError
from rs_estimator.bag.replay import replay, variants
from rs_estimator.filters import batch_filter

HERE = Path(__file__).resolve().parent
FIXTURE = HERE.parent.parent / 'shared' / 'fixtures' / 'rosbag2' / 'talker'
RS_BAG = [sys.executable, '-m', 'rs_estimator.bag.cli']
V3S = 'geometry_msgs/msg/Vector3Stamped'
FILTER = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.2],
          'filter.mode': 'kf', 'filter.P0': [2.0], 'filter.x0': [0.3],
          'measurements.names': ['y'], 'measurements.y.topic': '/measurement',
          'measurements.y.type': V3S, 'measurements.y.fields': ['vector.x']}
T0 = 3_000_000_000
DT = 10_000_000


def _data(n, seed=4):
    return np.random.default_rng(seed).standard_normal(n).cumsum() * 0.1


def _stamp(k):
    return T0 + k * DT


def _reference(Y):
    cfg = variants(FILTER)[0].config
    m = cfg.model
    return batch_filter(m.A, m.BBt, m.C, m.DDt, Y[:, None], theta=0.0, Q=cfg.filter.Q,
                        x0=cfg.filter.x0, P0=cfg.filter.P0)


@functools.lru_cache(maxsize=None)
def _typestore():
    """One typestore per session: rosbags compiles its serialisers per typestore, so a new
    one per message made writing a 2000-message bag take 17-25 s (0.04 s now)."""
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


def _v3s_cdr(k, y):
    ts = _typestore()
    V = ts.types[V3S]
    H = ts.types['std_msgs/msg/Header']
    Tm = ts.types['builtin_interfaces/msg/Time']
    V3 = ts.types['geometry_msgs/msg/Vector3']
    s = _stamp(k)
    msg = V(header=H(stamp=Tm(sec=s // 10**9, nanosec=s % 10**9), frame_id='imu'),
            vector=V3(x=float(y), y=0.0, z=0.0))
    return bytes(ts.serialize_cdr(msg, V3S))


def _v3s_schema():
    from rs_estimator.bag.msgdef import full_definition
    return full_definition(V3S).encode()


def write_rosbags(path, Y, version=9, storage='mcap', qos=None, extra=None):
    from rosbags.rosbag2 import StoragePlugin, Writer
    ts = _typestore()
    plugin = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[storage]
    with Writer(path, version=version, storage_plugin=plugin) as w:
        kw = {} if qos is None else {'offered_qos_profiles': qos}
        c = w.add_connection('/measurement', V3S, typestore=ts, **kw)
        for k, y in enumerate(Y):
            w.write(c, _stamp(k), _v3s_cdr(k, y))
    return path


def write_mcap_lib(path, Y, compression='zstd', chunked=True, extra_channels=()):
    """The mcap library's Writer; ``extra_channels``: (topic, msg enc, schema name, schema
    enc, schema data, payload) written beside every measurement."""
    from mcap.writer import CompressionType, Writer
    comp = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
            'none': CompressionType.NONE}[compression]
    with open(path, 'wb') as f:
        w = Writer(f, chunk_size=4096, compression=comp, use_chunking=chunked)
        w.start('ros2', 'test')
        c = w.register_channel('/measurement', 'cdr',
                               w.register_schema(V3S, 'ros2msg', _v3s_schema()))
        extras = []
        for topic, enc, sname, senc, sdata, payload in extra_channels:
            extras.append((w.register_channel(topic, enc, w.register_schema(sname, senc, sdata)),
                           payload))
        for k, y in enumerate(Y):
            w.add_message(c, log_time=_stamp(k), publish_time=_stamp(k), data=_v3s_cdr(k, y))
            for cid, payload in extras:
                w.add_message(cid, log_time=_stamp(k), publish_time=_stamp(k), data=payload)
        w.finish()
    return path


def write_mcap_ros2(path, Y, start=0):
    from types import SimpleNamespace as NS
    from mcap_ros2.writer import Writer
    with open(path, 'wb') as f:
        w = Writer(f)
        schema = w.register_msgdef(V3S, _v3s_schema().decode())
        for k, y in enumerate(Y, start=start):
            s = _stamp(k)
            msg = NS(header=NS(stamp=NS(sec=s // 10**9, nanosec=s % 10**9), frame_id='imu'),
                     vector=NS(x=float(y), y=0.0, z=0.0))
            w.write_message('/measurement', schema, msg, log_time=s, publish_time=s)
        w.finish()
    return path


def run_cli(*args, timeout=120):
    return subprocess.run(RS_BAG + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, 'PYTHONDONTWRITEBYTECODE': '1'})


def assert_one_line_error(r, *words):
    assert r.returncode != 0, r.stdout
    assert 'Traceback' not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith('rs-bag: error')]
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _config_file(tmp_path, **over):
    p = tmp_path / 'filter.yaml'
    p.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': {**FILTER, **over}}}))
    return p


# ----------------------------------------------------------------------------- writers

WRITERS = ['rosbags-mcap-v8', 'rosbags-mcap-v9', 'rosbags-sqlite3-v8', 'rosbags-sqlite3-v9',
           'mcap-zstd', 'mcap-lz4', 'mcap-none', 'mcap-unchunked', 'mcap_ros2']


def write_with(writer, tmp_path, Y):
    if writer.startswith('rosbags'):
        _, storage, v = writer.split('-')
        return write_rosbags(tmp_path / writer, Y, version=int(v[1:]), storage=storage)
    if writer == 'mcap_ros2':
        return write_mcap_ros2(tmp_path / 'b.mcap', Y)
    comp = writer.split('-')[1]
    return write_mcap_lib(tmp_path / 'b.mcap', Y, 'none' if comp == 'unchunked' else comp,
                          chunked=comp != 'unchunked')


@pytest.mark.parametrize('writer', WRITERS)
def test_every_writer_replays_to_the_reference_filter(tmp_path, writer):
    Y = _data(300)
    path = write_with(writer, tmp_path, Y)
    ts = BagReader(path).topics()
    assert (ts['/measurement'].type, ts['/measurement'].count) == (V3S, 300)
    for engine in ('step', 'batch'):
        res = replay(str(path), variants(FILTER), engine=engine, progress=False)
        assert res.error is None
        np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('version', [8, 9])
def test_sqlite3_without_metadata_and_bare_db3(tmp_path, version):
    Y = _data(120)
    bag = write_rosbags(tmp_path / f'v{version}', Y, version=version, storage='sqlite3')
    (bag / 'metadata.yaml').unlink()
    (db3,) = bag.glob('*.db3')
    for path in (bag, db3):
        r = run_cli('info', path)
        assert r.returncode == 0, r.stderr
        assert any(ln.split() == ['/measurement', V3S, '120'] for ln in r.stdout.splitlines())
        res = replay(str(path), variants(FILTER), progress=False)
        np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- damage

def test_cut_unchunked_file_yields_every_complete_message(tmp_path):
    Y = _data(501)
    p = write_mcap_lib(tmp_path / 'u.mcap', Y, 'none', chunked=False)
    data = p.read_bytes()
    payloads = [_v3s_cdr(k, y) for k, y in enumerate(Y)]
    ends, pos = [], 0
    for pl in payloads:       # each payload is unique (its stamp): where its record ends
        pos = data.index(pl, pos) + len(pl)
        ends.append(pos)
    cut = tmp_path / 'cut.mcap'
    for at in (ends[300] - 5, ends[450] - 30, ends[250] + 3, ends[499] + 1, ends[100]):
        cut.write_bytes(data[:at])
        got = []
        with pytest.raises(BagError, match='truncated'):
            for _, _, blk in BagReader(cut).blocks():
                got.extend(blk.payload(i) for i in range(len(blk)))
        assert got == payloads[:sum(e <= at for e in ends)]


def test_unknown_opcodes_are_skipped(tmp_path):
    Y = _data(50)
    p = write_mcap_lib(tmp_path / 'u.mcap', Y, 'none', chunked=False)
    data = p.read_bytes()
    at = data.index(_v3s_cdr(20, Y[20])) + len(_v3s_cdr(20, Y[20]))
    private = bytes([0x20]) + (5).to_bytes(8, 'little') + b'hello'     # reserved, unknown
    vendor = bytes([0x85]) + (3).to_bytes(8, 'little') + b'abc'        # private range
    bad = tmp_path / 'x.mcap'
    bad.write_bytes(data[:at] + private + vendor + data[at:])
    res = replay(str(bad), variants(FILTER), progress=False)
    np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)


def test_cut_before_the_channels_says_truncated(tmp_path):
    p = write_rosbags(tmp_path / 'r', _data(100))
    (f,) = p.glob('*.mcap')
    data = f.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:data.index(b'/measurement')])
    cfg = _config_file(tmp_path)
    r = run_cli('replay', cut, '--config', cfg, '--quiet')
    line = assert_one_line_error(r, str(cut), 'truncated at byte')
    assert "'/measurement'" in line
    r = run_cli('info', cut)
    assert r.returncode == 1 and 'truncated at byte' in r.stderr and 'Traceback' not in r.stderr


def test_info_of_a_truncated_file_reports_and_exits_nonzero(tmp_path):
    p = write_mcap_ros2(tmp_path / 'a.mcap', _data(400))
    data = p.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    r = run_cli('info', cut)
    assert r.returncode == 1
    assert f'rs-bag: damaged: {cut}: truncated at byte {len(data) * 2 // 3}' in r.stderr
    assert run_cli('info', cut, '--lenient').returncode == 0


def test_flipped_byte_in_a_schema_uses_the_installed_definition(tmp_path):
    Y = _data(1000)
    p = write_rosbags(tmp_path / 'r', Y)
    (f,) = p.glob('*.mcap')
    data = bytearray(f.read_bytes())
    at = data.index(b'string frame_id')     # the schema record in the data section
    data[at + 9] = 0xFF              # not UTF-8 any more
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    from mcap.reader import make_reader
    with open(bad, 'rb') as fh:      # the mcap library reads all 1000 messages
        assert sum(1 for _ in make_reader(fh).iter_messages()) == 1000
    for engine in ('step', 'batch'):
        res = replay(str(bad), variants(FILTER), progress=False, engine=engine)
        assert res.error is None
        np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)
    r = run_cli('replay', bad, '--config', _config_file(tmp_path), '--quiet')
    assert r.returncode == 0, r.stderr
    assert f'rs-bag: warning: {bad}: the schema of {V3S} is not valid UTF-8' in r.stderr


def test_corrupt_chunk_names_file_and_offset(tmp_path):
    Y = _data(2000)
    p = write_mcap_lib(tmp_path / 'c.mcap', Y, 'none')
    data = bytearray(p.read_bytes())
    at = data.index(_v3s_cdr(1500, Y[1500]))
    data[at + 20] ^= 0x55
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    cfg = _config_file(tmp_path)
    r = run_cli('replay', bad, '--config', cfg, '--quiet')
    assert r.returncode == 1 and 'Traceback' not in r.stderr
    assert f'ERROR: {bad}: corrupt data at byte ' in r.stdout and 'CRC' in r.stdout


# ----------------------------------------------------------------------------- topics

def test_service_event_topic_is_listed_and_skipped(tmp_path):
    Y = _data(80)
    event = ('/add/_service_event', 'cdr', 'example_interfaces/srv/AddTwoInts_Event',
             'ros2msg', b'int64 a\n', bytes([0, 1, 0, 0]) + (7).to_bytes(8, 'little'))
    action = ('/fib/_action/feedback', 'cdr', 'example_interfaces/action/Fibonacci_'
              'FeedbackMessage', 'ros2msg', b'int32 x\n', bytes([0, 1, 0, 0, 1, 0, 0, 0]))
    p = write_mcap_lib(tmp_path / 's.mcap', Y, extra_channels=[event, action])
    r = run_cli('info', p)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert any(ln.split()[:3] == ['/add/_service_event',
                                  'example_interfaces/srv/AddTwoInts_Event', '80'] and
               'skipped' in ln for ln in lines)
    assert any(ln.split()[:2] == ['/fib/_action/feedback',
                                  'example_interfaces/action/Fibonacci_FeedbackMessage']
               for ln in lines)
    res = replay(str(p), variants(FILTER), progress=False, output=str(tmp_path / 'out'))
    np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)
    assert '/add/_service_event' not in BagReader(tmp_path / 'out').topics()


def test_json_channel_is_refused_by_name(tmp_path):
    Y = _data(40)
    js = ('/status', 'json', 'Status', 'jsonschema', b'{"type": "object"}', b'{"x": 1.5}')
    p = write_mcap_lib(tmp_path / 'j.mcap', Y, extra_channels=[js])
    cfg = _config_file(tmp_path, **{'measurements.y.topic': '/status',
                                    'measurements.y.type': 'std_msgs/msg/Float64',
                                    'measurements.y.fields': ['data']})
    p2 = write_mcap_lib(tmp_path / 'j2.mcap', Y, extra_channels=[
        ('/status', 'json', 'std_msgs/msg/Float64', 'jsonschema', b'{}', b'{"data": 1.5}')])
    r = run_cli('replay', p2, '--config', cfg, '--quiet')
    assert_one_line_error(r, str(p2), "'/status'", 'json')
    r = run_cli('info', p)
    assert any(ln.split()[0] == '/status' and 'json encoding' in ln
               for ln in r.stdout.splitlines())
    res = replay(str(p), variants(FILTER), progress=False)     # the CDR topic replays
    np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)


def test_split_bag_of_twelve_files_without_metadata(tmp_path):
    Y = _data(12 * 25)
    d = tmp_path / 'split'
    d.mkdir()
    for i in range(12):
        write_mcap_ros2(d / f'split_{i}.mcap', Y[25 * i:25 * (i + 1)], start=25 * i)
    res = replay(str(d), variants(FILTER), progress=False)
    np.testing.assert_allclose(res.results[0].x, _reference(Y), rtol=1e-12, atol=1e-12)
    r = run_cli('info', d)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert 'messages:  300' in out
    span = (_stamp(299) - _stamp(0))
    assert f'duration:  {span // 10**9}.{span % 10**9:09d} s' in out
    assert out[1] == 'files:     ' + ', '.join(str(d / f'split_{i}.mcap') for i in range(12))


# ----------------------------------------------------------------------------- types, output

def test_replay_output_keeps_qos_schemas_and_bytes_of_uninstalled_types(tmp_path):
    from mcap.reader import make_reader
    Y = _data(60)
    thing = ('/thing', 'cdr', 'my_pkg/msg/Thing', 'ros2msg', b'float64 a\n',
             bytes([0, 1, 0, 0]) + np.float64(2.5).tobytes())
    p = write_mcap_lib(tmp_path / 'in.mcap', Y, extra_channels=[thing])
    # give the input channels QoS as rosbag2 records them: best effort, and transient local
    # with a lifespan (rewrite with the library so the metadata is the recorded one)
    qos = {'/measurement': '- history: 1\n  depth: 5\n  reliability: 2\n  durability: 2\n'
                           '  lifespan:\n    sec: 3\n    nsec: 0\n',
           '/thing': '- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n'}
    from mcap.writer import Writer
    src = tmp_path / 'qos.mcap'
    with open(p, 'rb') as fin, open(src, 'wb') as fout:
        rd = make_reader(fin)
        w = Writer(fout)
        w.start('ros2', 'test')
        ids = {}
        for sc, ch, m in rd.iter_messages():
            if ch.topic not in ids:
                ids[ch.topic] = w.register_channel(
                    ch.topic, 'cdr', w.register_schema(sc.name, sc.encoding, sc.data),
                    {'offered_qos_profiles': qos[ch.topic]})
            w.add_message(ids[ch.topic], log_time=m.log_time, publish_time=m.publish_time,
                          data=m.data)
        w.finish()
    out = tmp_path / 'out'
    r = run_cli('replay', src, '--config', _config_file(tmp_path), '--quiet', '--output', out)
    assert r.returncode == 0, r.stderr

    def channels(path):
        got = {}
        with open(path, 'rb') as f:
            for sc, ch, m in make_reader(f).iter_messages():
                g = got.setdefault(ch.topic, [ch.metadata.get('offered_qos_profiles'),
                                              (sc.name, sc.encoding, sc.data), []])
                g[2].append(m.data)
        return got
    a = channels(src)
    b = channels(next(out.glob('*.mcap')))
    for topic in ('/measurement', '/thing'):
        assert b[topic] == a[topic], topic
    assert len(b['/rs_estimator/state'][2]) == 60


def test_replay_output_is_atomic_and_force_overwrites(tmp_path, monkeypatch):
    import rs_estimator.bag.replay as rp
    Y = _data(50)
    p = write_mcap_ros2(tmp_path / 'in.mcap', Y)
    out = tmp_path / 'out'

    def boom(*a, **k):
        raise RuntimeError('disk full')
    monkeypatch.setattr(rp, '_write_estimates', boom)
    with pytest.raises(RuntimeError):
        replay(str(p), variants(FILTER), output=str(out), engine='step', progress=False)
    assert sorted(os.listdir(tmp_path)) == ['in.mcap']       # nothing left behind
    monkeypatch.undo()
    cfg = _config_file(tmp_path)
    assert run_cli('replay', p, '--config', cfg, '--quiet', '--output', out).returncode == 0
    r = run_cli('replay', p, '--config', cfg, '--quiet', '--output', out)
    assert_one_line_error(r, str(out), 'exists', '--force')
    r = run_cli('replay', p, '--config', cfg, '--quiet', '--output', out, '--force')
    assert r.returncode == 0, r.stderr
    assert BagReader(out).topics()['/rs_estimator/state'].count == 50


# ----------------------------------------------------------------------------- errors

def _meta_bag(tmp_path, text):
    d = tmp_path / 'bag'
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    write_mcap_ros2(d / 'bag_0.mcap', _data(10))
    (d / 'metadata.yaml').write_bytes(text if isinstance(text, bytes) else text.encode())
    return d


@pytest.mark.parametrize('text,words', [
    ('rosbag2_bagfile_information: [unclosed', ['not valid YAML', 'line 1']),
    ('- a\n- b\n', ['no rosbag2_bagfile_information']),
    ('rosbag2_bagfile_information:\n  relative_file_paths: [bag_0.mcap]\n'
     '  topics_with_message_count:\n  - message_count: 3\n', ['[0] has no topic_metadata']),
    ('rosbag2_bagfile_information:\n  relative_file_paths: [bag_0.mcap]\n'
     '  topics_with_message_count:\n  - topic_metadata: {type: std_msgs/msg/String}\n',
     ['topic_metadata has no name']),
])
def test_malformed_metadata_is_one_line(tmp_path, text, words):
    d = _meta_bag(tmp_path, text)
    assert_one_line_error(run_cli('info', d), str(d / 'metadata.yaml'), *words)


def _cli_in_process(args, capsys):
    from rs_estimator.bag import cli
    code = cli.main([str(a) for a in args])
    err = capsys.readouterr().err
    return code, err


_yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 10**12) | st.text(max_size=8) |
    st.sampled_from(['bag_0.mcap', 'mcap', 'sqlite3', 'std_msgs/msg/String', '/topic']),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
        st.sampled_from(['rosbag2_bagfile_information', 'topics_with_message_count',
                         'topic_metadata', 'name', 'type', 'message_count',
                         'relative_file_paths', 'files', 'path', 'storage_identifier',
                         'starting_time', 'duration', 'nanoseconds', 'version',
                         'offered_qos_profiles', 'compression_mode']), inner, max_size=4),
    max_leaves=12)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=_yaml_values, junk=st.binary(max_size=40))
def test_fuzz_metadata_never_a_traceback(tmp_path, capsys, doc, junk):
    text = yaml.safe_dump({'rosbag2_bagfile_information': doc}) if junk[:1] != b'\x00' \
        else junk[1:]
    d = _meta_bag(tmp_path, text)
    code, err = _cli_in_process(['info', d], capsys)
    if code:
        lines = err.strip().splitlines()
        assert lines and all(ln.startswith('rs-bag: ') for ln in lines), err
        # a BagError (naming the file), never the catch-all for an unexpected exception
        assert str(d) in lines[-1] and 'internal error' not in err, err


_GOOD = {}


def _good_mcap():
    if 'data' not in _GOOD:
        import tempfile
        with tempfile.TemporaryDirectory() as t:
            p = write_mcap_lib(Path(t) / 'g.mcap', _data(40), 'zstd')
            _GOOD['data'] = p.read_bytes()
    return _GOOD['data']


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0),
                                                         st.integers(1, 255)), max_size=4))
def test_fuzz_file_bytes_never_a_traceback(tmp_path, capsys, cut, flips):
    data = bytearray(_good_mcap())
    for where, x in flips:
        data[int(where * (len(data) - 1))] ^= x
    data = bytes(data[:int(cut * len(data)) + 1])
    p = tmp_path / 'f.mcap'
    p.write_bytes(data)
    try:
        n = sum(len(b) for _, _, b in BagReader(p).blocks())
        assert 0 <= n <= 40
    except BagError as exc:
        assert str(p) in str(exc) and '\n' not in str(exc)
    code, err = _cli_in_process(['info', p], capsys)
    assert 'internal error' not in err, err
    for ln in err.strip().splitlines():
        assert ln.startswith('rs-bag: ') and str(p) in ln, err


@pytest.mark.skipif(not FIXTURE.is_dir(), reason=f'rosbag2 fixture not at {FIXTURE}')
def test_rosbag2_fixture_through_the_cli():
    r = run_cli('info', FIXTURE)
    assert r.returncode == 0, r.stderr
    assert any(ln.split() == ['/topic', 'std_msgs/msg/String', '10']
               for ln in r.stdout.splitlines())

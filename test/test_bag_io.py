"""MCAP and rosbag2 bag I/O (rs_estimator.bag.mcap_io, bag, cdr, msgdef).

References that share no code with ours: the `mcap` package's reader and writer,
mcap-ros2-support's CDR serializer and decoder, rclpy's serializer, and a bag written by
rosbag2 itself (the fixture). Damaged files are cut at many byte offsets; the messages that
must survive are found by searching the uncompressed file for their payloads.
"""

import os
import shutil

import numpy as np
import pytest
import yaml

from rs_estimator.bag import cdr
from rs_estimator.bag.bag import BagReader, BagTopicError, BagWriter
from rs_estimator.bag.mcap_io import (BagCorruptError, BagError, BagTruncatedError,
                                      McapReader, McapWriter)
from rs_estimator.bag.msgdef import dependencies, full_definition, type_hash

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURE = os.path.join(HERE, '..', '..', 'shared', 'fixtures', 'rosbag2', 'talker')
needs_fixture = pytest.mark.skipif(not os.path.isdir(FIXTURE),
                                   reason=f'rosbag2 fixture not at {FIXTURE}')


def _payload(i: int) -> bytes:
    # Unique, recognisable payloads of varying length.
    return b'msg%06d|' % i + bytes([i % 251]) * (i % 7)


def _read_all(path):
    r = McapReader(path)
    out = []
    for b in r.blocks():
        for i in range(len(b)):
            out.append((r.channels[int(b.channel[i])].topic, int(b.log_time[i]), b.payload(i)))
    return out


def _write_sample(path, compression='zstd', chunk_size=2048, n=300):
    w = McapWriter(path, compression=compression, chunk_size=chunk_size)
    s = w.add_schema('std_msgs/msg/String', 'ros2msg', b'string data\n')
    a = w.add_channel('/a', s, 'cdr', {'offered_qos_profiles': 'x'})
    b = w.add_channel('/b', s, 'cdr')
    expected = []
    for i in range(n):
        ch, topic = (a, '/a') if i % 3 else (b, '/b')
        w.write(ch, 1000 + 10 * i, _payload(i))
        expected.append((topic, 1000 + 10 * i, _payload(i)))
    w.close()
    return expected


@pytest.mark.parametrize('compression', ['zstd', 'lz4', ''])
def test_writer_read_by_mcap_library(tmp_path, compression):
    from mcap.reader import make_reader
    p = str(tmp_path / 'a.mcap')
    expected = _write_sample(p, compression)
    with open(p, 'rb') as f:
        r = make_reader(f)
        got = [(c.topic, m.log_time, m.data) for _, c, m in r.iter_messages()]
        summary = r.get_summary()
    assert got == expected
    assert summary.statistics.message_count == len(expected)
    assert {c.topic: c.metadata for c in summary.channels.values()}['/a'] == \
        {'offered_qos_profiles': 'x'}
    assert _read_all(p) == expected


def test_blocks_and_singles_interleave_by_time(tmp_path):
    from mcap.reader import make_reader
    p = str(tmp_path / 'b.mcap')
    w = McapWriter(p, chunk_size=1000, auto_flush=1 << 30)
    s = w.add_schema('x', 'ros2msg', b'')
    a = w.add_channel('/a', s)
    b = w.add_channel('/b', s)
    t = np.arange(200) * 7
    w.write_block(a, t, np.arange(200 * 5, dtype=np.int64).astype(np.uint8).reshape(200, 5))
    for i in range(0, 1400, 10):
        w.write(b, i, b'%d' % i)
    w.close()
    with open(p, 'rb') as f:
        got = [(m.log_time, c.topic) for _, c, m in make_reader(f).iter_messages(
            log_time_order=False)]
    times = [g[0] for g in got]
    assert times == sorted(times)                         # file order is time order
    assert len(got) == 200 + 140
    # ties: the block was added first, so /a precedes /b at equal stamps
    ties = [g for g in got if g[0] % 70 == 0]
    assert all(ties[i][1] == '/a' and ties[i + 1][1] == '/b' for i in range(0, len(ties), 2))


@pytest.mark.parametrize('compression', ['', 'lz4'])
def test_reads_files_written_by_the_mcap_library(tmp_path, compression):
    from mcap.writer import CompressionType, Writer
    p = str(tmp_path / 'lib.mcap')
    comp = {'': CompressionType.NONE, 'lz4': CompressionType.LZ4}[compression]
    with open(p, 'wb') as f:
        w = Writer(f, chunk_size=512, compression=comp)
        w.start('ros2', 'test')
        s = w.register_schema('x', 'ros2msg', b'')
        c = w.register_channel('/x', 'cdr', s)
        for i in range(500):
            w.add_message(c, log_time=5 * i, publish_time=5 * i, data=_payload(i))
        w.finish()
    assert _read_all(p) == [('/x', 5 * i, _payload(i)) for i in range(500)]


def _complete_before(data: bytes, expected, cut: int) -> int:
    """How many messages (in file order) lie wholly before byte ``cut``."""
    n = 0
    for _, _, payload in expected:
        end = data.find(payload) + len(payload)
        assert end >= len(payload)
        if end <= cut:
            n += 1
        else:
            break
    return n


def test_cut_at_every_offset_uncompressed(tmp_path):
    p = str(tmp_path / 'full.mcap')
    expected = _write_sample(p, compression='', chunk_size=700, n=120)
    data = open(p, 'rb').read()
    cut_path = str(tmp_path / 'cut.mcap')
    for cut in range(0, len(data) - 1, 5):
        with open(cut_path, 'wb') as f:
            f.write(data[:cut])
        got = []
        with pytest.raises(BagError) as info:
            r = McapReader(cut_path)
            for b in r.blocks():
                for i in range(len(b)):
                    got.append((r.channels[int(b.channel[i])].topic, int(b.log_time[i]),
                                b.payload(i)))
        assert isinstance(info.value, (BagTruncatedError, BagCorruptError))
        want = _complete_before(data, expected, cut)
        assert got == expected[:want], f'cut at byte {cut}'
        if want:
            assert str(want) in str(info.value)


def test_cut_compressed_yields_whole_chunks_then_errors(tmp_path):
    p = str(tmp_path / 'full.mcap')
    expected = _write_sample(p, compression='zstd', chunk_size=600, n=400)
    data = open(p, 'rb').read()
    from mcap.reader import make_reader
    with open(p, 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    cut_path = str(tmp_path / 'cut.mcap')
    rng = np.random.default_rng(0)
    for cut in sorted(set(rng.integers(0, len(data) - 1, 150).tolist())):
        with open(cut_path, 'wb') as f:
            f.write(data[:cut])
        got = []
        with pytest.raises(BagError):
            r = McapReader(cut_path)
            for b in r.blocks():
                got.extend(b.payload(i) for i in range(len(b)))
        assert got == [e[2] for e in expected[:len(got)]]
        # every chunk that ends before the cut was read completely
        whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        n_whole = sum(1 for e in expected if whole and e[1] <= whole[-1].message_end_time)
        assert len(got) >= n_whole


def test_corrupt_chunk_is_detected_after_the_good_ones(tmp_path):
    p = str(tmp_path / 'full.mcap')
    expected = _write_sample(p, compression='', chunk_size=700, n=120)
    data = bytearray(open(p, 'rb').read())
    pos = data.find(_payload(60))
    data[pos + 2] ^= 0xFF
    bad = str(tmp_path / 'bad.mcap')
    open(bad, 'wb').write(bytes(data))
    got = []
    with pytest.raises(BagCorruptError, match='CRC'):
        r = McapReader(bad)
        for b in r.blocks():
            got.extend(b.payload(i) for i in range(len(b)))
    assert 0 < len(got) < 60
    assert got == [e[2] for e in expected[:len(got)]]


def test_not_an_mcap(tmp_path):
    p = tmp_path / 'x.mcap'
    p.write_bytes(b'hello world, not a bag')
    with pytest.raises(BagCorruptError, match='magic'):
        McapReader(str(p))


# ----------------------------------------------------------------------------- CDR

def _rclpy_messages():
    from geometry_msgs.msg import PointStamped, Vector3Stamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Imu, JointState
    from std_msgs.msg import Float64, Float64MultiArray
    v = Vector3Stamped()
    v.header.stamp.sec, v.header.stamp.nanosec, v.header.frame_id = 5, 7, 'base_link'
    v.vector.x, v.vector.y, v.vector.z = 1.5, -2.25, 1e-300
    p = PointStamped()
    p.header.frame_id = ''
    p.point.z = 3.0
    imu = Imu()
    imu.header.frame_id = 'imu'
    imu.orientation.w = 1.0
    imu.orientation_covariance = [float(i) for i in range(9)]
    imu.linear_acceleration.z = 9.81
    j = JointState()
    j.header.frame_id = 'map'
    j.name = ['position', 'velocity', 'P[0,0]']
    j.position = [1.0, 2.0, 3.0]
    c = Clock()
    c.clock.sec = 12
    return [('geometry_msgs/msg/Vector3Stamped', v), ('geometry_msgs/msg/PointStamped', p),
            ('sensor_msgs/msg/Imu', imu), ('sensor_msgs/msg/JointState', j),
            ('std_msgs/msg/Float64', Float64(data=-0.5)),
            ('std_msgs/msg/Float64MultiArray', Float64MultiArray(data=[1.0, 2.0, 4.0])),
            ('rosgraph_msgs/msg/Clock', c)]


def _plain(msg):
    # rclpy message -> nested namespaces with lists (mcap_ros2's encoder wants lists)
    from types import SimpleNamespace
    if not hasattr(msg, 'get_fields_and_field_types'):
        return msg.tolist() if isinstance(msg, np.ndarray) else msg
    out = SimpleNamespace()
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        if isinstance(v, (list, tuple)) or hasattr(v, 'tolist'):
            v = [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v.tolist()
        else:
            v = _plain(v)
        setattr(out, name, v)
    return out


@pytest.mark.parametrize('case', range(7))
def test_cdr_against_rclpy_and_mcap_ros2(case):
    from mcap_ros2._dynamic import serialize_dynamic
    from rclpy.serialization import deserialize_message, serialize_message
    type_name, msg = _rclpy_messages()[case]
    ours = cdr.encode_one(type_name, cdr.message_to_columns(type_name, msg))
    # rclpy reads our bytes back as the same message
    assert deserialize_message(ours, type(msg)) == msg
    # byte-equal to mcap-ros2-support's encoder (which, like us, zero-fills padding; rclpy
    # leaves padding and up to 8 trailing bytes uninitialised, so it is compared decoded)
    enc = serialize_dynamic(type_name, full_definition(type_name))[type_name]
    assert enc(_plain(msg)) == ours
    # our decoder reads rclpy's bytes
    raw = np.frombuffer(serialize_message(msg), np.uint8)[None, :]
    cols = cdr.decode_rows(type_name, raw)
    obj = cdr.columns_to_objects(type_name, cols, 1)[0]
    assert cdr.encode_one(type_name, cdr.message_to_columns(type_name, obj)) == ours


def test_cdr_groups_by_frame_id_length():
    t = 'geometry_msgs/msg/Vector3Stamped'
    frames = np.array(['a', 'abcdef', 'a', '', 'abcdef'], dtype=object)
    cols = {'header.stamp.sec': np.arange(5), 'header.frame_id': frames,
            'vector.x': np.arange(5) * 0.5}
    parts = cdr.encode_rows(t, cols, 5)
    rows_by_index = {}
    for idx, rows in parts:
        for i, r in zip(idx.tolist(), rows):
            rows_by_index[i] = r.tobytes()
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    dec = DecoderFactory().decoder_for('cdr', Schema(id=1, name=t, encoding='ros2msg',
                                                     data=full_definition(t).encode()))
    for i in range(5):
        m = dec(rows_by_index[i])
        assert (m.header.frame_id, m.header.stamp.sec, m.vector.x) == (frames[i], i, 0.5 * i)


@needs_fixture
def test_definitions_match_rosbag2():
    from mcap.reader import make_reader
    with open(os.path.join(FIXTURE, 'talker.mcap'), 'rb') as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary()
                   .schemas.values()}
    assert full_definition('std_msgs/msg/String') == schemas['std_msgs/msg/String']
    # rosbag2 (2020) repeated dependencies; the set and the main text agree
    main = schemas['rcl_interfaces/msg/ParameterEvent'].split('=' * 80)[0]
    assert full_definition('rcl_interfaces/msg/ParameterEvent').split('=' * 80)[0] == main
    assert dependencies('rcl_interfaces/msg/ParameterEvent') == [
        'builtin_interfaces/msg/Time', 'rcl_interfaces/msg/Parameter',
        'rcl_interfaces/msg/ParameterValue']


def test_type_hash_from_the_install():
    h = type_hash('geometry_msgs/msg/Vector3Stamped')
    assert h.startswith('RIHS01_') and len(h) == 7 + 64


# ----------------------------------------------------------------------------- bags

@needs_fixture
def test_rosbag2_fixture_v4():
    r = BagReader(FIXTURE)
    ts = r.topics()
    assert {t: (i.type, i.count) for t, i in ts.items()} == {
        '/topic': ('std_msgs/msg/String', 10), '/rosout': ('rcl_interfaces/msg/Log', 10),
        '/parameter_events': ('rcl_interfaces/msg/ParameterEvent', 0)}
    from mcap.reader import make_reader
    with open(os.path.join(FIXTURE, 'talker.mcap'), 'rb') as f:
        ref = [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages()]
    got = [(t, lt, m) for t, lt, m in r.messages()]
    assert [(t, lt) for t, lt, _ in got] == ref
    texts = [m.data for t, _, m in got if t == '/topic']
    assert texts == [f'Hello, world! {i}' for i in range(10)]
    logs = [m for t, _, m in got if t == '/rosout']     # mcap_ros2 fallback (string fields)
    assert all(isinstance(m.msg, str) for m in logs)


@needs_fixture
def test_bare_mcap_file_and_several_files(tmp_path):
    bare = BagReader(os.path.join(FIXTURE, 'talker.mcap'))
    assert bare.topics()['/topic'].count == 10
    # a bag of two files listed in metadata.yaml: read in order
    d = tmp_path / 'multi'
    d.mkdir()
    shutil.copy(os.path.join(FIXTURE, 'talker.mcap'), d / 'a_0.mcap')
    shutil.copy(os.path.join(FIXTURE, 'talker.mcap'), d / 'a_1.mcap')
    meta = yaml.safe_load(open(os.path.join(FIXTURE, 'metadata.yaml')))
    meta['rosbag2_bagfile_information']['relative_file_paths'] = ['a_0.mcap', 'a_1.mcap']
    (d / 'metadata.yaml').write_text(yaml.safe_dump(meta))
    msgs = [m.data for t, _, m in BagReader(str(d)).messages(['/topic'])]
    assert msgs == [f'Hello, world! {i}' for i in range(10)] * 2


def test_bag_writer_metadata_and_topic_errors(tmp_path):
    out = str(tmp_path / 'bag')
    with BagWriter(out) as w:
        w.add_topic('/y', 'geometry_msgs/msg/Vector3Stamped')
        st = 5_000_000_000 + np.arange(10) * 1_000_000
        w.write_columns('/y', st, {'header.stamp.sec': st // 10**9,
                                   'header.stamp.nanosec': st % 10**9, 'vector.x': 1.0})
    meta = yaml.safe_load(open(os.path.join(out, 'metadata.yaml')))['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['relative_file_paths'] == ['bag_0.mcap']
    assert meta['message_count'] == 10
    assert meta['starting_time']['nanoseconds_since_epoch'] == 5_000_000_000
    assert meta['duration']['nanoseconds'] == 9_000_000
    t = meta['topics_with_message_count'][0]
    assert t['message_count'] == 10 and t['topic_metadata']['serialization_format'] == 'cdr'
    # as rosbag2 does, the MCAP carries the same information in a 'rosbag2' Metadata record
    from mcap.reader import make_reader
    with open(os.path.join(out, 'bag_0.mcap'), 'rb') as f:
        (rec,) = list(make_reader(f).iter_metadata())
    assert rec.name == 'rosbag2' and yaml.safe_load(rec.metadata['serialized_metadata']) == meta
    r = BagReader(out)
    with pytest.raises(BagTopicError) as e:
        r.require('/measurement', 'geometry_msgs/msg/Vector3Stamped')
    assert '/y [geometry_msgs/msg/Vector3Stamped] 10 messages' in str(e.value)
    with pytest.raises(BagTopicError, match='has type geometry_msgs/msg/Vector3Stamped, '
                                            'expected sensor_msgs/msg/Imu'):
        r.require('/y', 'sensor_msgs/msg/Imu')
    with pytest.raises(FileExistsError):
        BagWriter(out)


def test_summary_less_file_is_still_listed(tmp_path):
    p = str(tmp_path / 'x.mcap')
    _write_sample(p, compression='', chunk_size=500, n=100)
    data = open(p, 'rb').read()
    cut = str(tmp_path / 'cut.mcap')
    open(cut, 'wb').write(data[:len(data) // 2])
    ts = BagReader(cut).topics()
    assert set(ts) == {'/a', '/b'}
    assert 0 < ts['/a'].count + ts['/b'].count < 100


@needs_fixture
def test_cli_info_on_the_fixture():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, '-m', 'rs_estimator.bag.cli', 'info', FIXTURE],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert 'version:   4 (mcap)' in lines
    assert 'start:     1585866235.112411371 s' in lines
    assert 'duration:  4.531096768 s' in lines
    assert 'messages:  20' in lines
    assert any(ln.split() == ['/topic', 'std_msgs/msg/String', '10'] for ln in lines)
    assert any(ln.split() == ['/parameter_events', 'rcl_interfaces/msg/ParameterEvent', '0']
               for ln in lines)


@needs_fixture
def test_schema_comparison_with_the_install():
    from mcap.reader import make_reader
    from rs_estimator.bag.msgdef import schema_matches
    with open(os.path.join(FIXTURE, 'talker.mcap'), 'rb') as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary()
                   .schemas.values()}
    for name, text in schemas.items():
        assert schema_matches(name, text), name
    changed = schemas['std_msgs/msg/String'].replace('string data', 'float64 data')
    assert not schema_matches('std_msgs/msg/String', changed)
    assert not schema_matches('no_such_pkg/msg/Thing', 'float64 a\n')


def test_types_not_installed_or_redefined_use_the_bags_schema(tmp_path):
    from mcap_ros2._dynamic import serialize_dynamic
    from types import SimpleNamespace
    p = str(tmp_path / 'custom.mcap')
    custom = 'float64 a\nstring b\nint32[] c\n'
    # a Vector3Stamped whose definition in this bag has an extra field
    v3s = full_definition('geometry_msgs/msg/Vector3Stamped').replace(
        'Vector3 vector\n', 'Vector3 vector\nfloat64 extra\n', 1)
    enc_c = serialize_dynamic('my_pkg/msg/Thing', custom)['my_pkg/msg/Thing']
    enc_v = serialize_dynamic('geometry_msgs/msg/Vector3Stamped', v3s)[
        'geometry_msgs/msg/Vector3Stamped']
    w = McapWriter(p)
    c1 = w.add_channel('/thing', w.add_schema('my_pkg/msg/Thing', 'ros2msg', custom.encode()))
    c2 = w.add_channel('/v', w.add_schema('geometry_msgs/msg/Vector3Stamped', 'ros2msg',
                                          v3s.encode()))
    for i in range(5):
        w.write(c1, i, enc_c(SimpleNamespace(a=i * 0.5, b='s%d' % i, c=[i, -i])))
        hdr = SimpleNamespace(stamp=SimpleNamespace(sec=i + 1, nanosec=0), frame_id='f')
        w.write(c2, i, enc_v(SimpleNamespace(header=hdr, extra=7.0, vector=SimpleNamespace(
            x=float(i), y=0.0, z=0.0))))
    w.close()
    got = list(BagReader(p).messages())
    things = [m for t, _, m in got if t == '/thing']
    assert [(m.a, m.b, list(m.c)) for m in things] == [(i * 0.5, 's%d' % i, [i, -i])
                                                       for i in range(5)]
    vs = [m for t, _, m in got if t == '/v']
    assert [(m.vector.x, m.extra) for m in vs] == [(float(i), 7.0) for i in range(5)]


def test_offline_modules_import_no_ros_and_no_matplotlib():
    import subprocess
    import sys
    code = ('import sys\n'
            'import rs_estimator.bag.cli, rs_estimator.bag.replay, rs_estimator.bag.record\n'
            'import rs_estimator.bag.play, rs_estimator.bag.plot, rs_estimator.bag.bag\n'
            'bad = [m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "rosidl_runtime_py", "matplotlib")]\n'
            'print(bad)\n')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == '[]'


def test_cut_file_written_by_the_mcap_library(tmp_path):
    # the mcap library puts schema and channel records inside the chunks: a cut must still
    # find them before the messages that use them
    from mcap.writer import CompressionType, Writer
    p = str(tmp_path / 'lib.mcap')
    with open(p, 'wb') as f:
        w = Writer(f, chunk_size=400, compression=CompressionType.NONE)
        w.start('ros2', 'test')
        s = w.register_schema('x', 'ros2msg', b'')
        c1 = w.register_channel('/x', 'cdr', s)
        expected = []
        for i in range(150):
            if i == 75:
                c2 = w.register_channel('/late', 'cdr', s)
            ch, topic = (c2, '/late') if i >= 75 and i % 2 else (c1, '/x')
            w.add_message(ch, log_time=i, publish_time=i, data=_payload(i))
            expected.append((topic, i, _payload(i)))
        w.finish()
    data = open(p, 'rb').read()
    cut_path = str(tmp_path / 'cut.mcap')
    for cut in range(0, len(data) - 1, 11):
        open(cut_path, 'wb').write(data[:cut])
        got = []
        with pytest.raises(BagError):
            r = McapReader(cut_path)
            for b in r.blocks():
                for i in range(len(b)):
                    got.append((r.channels[int(b.channel[i])].topic, int(b.log_time[i]),
                                b.payload(i)))
        assert got == expected[:_complete_before(data, expected, cut)], f'cut at {cut}'

"""Replay throughput: rs-bag replay of a 10^6-message bag vs decoding alone with the peers.

Same process, same bag, one after the other (min over --repeat runs):

* ``mcap_ros2``: mcap's reader with mcap-ros2-support's decoder, every message decoded
  (the issue-6 reference rate; the target is replay >= 3x this);
* ``rosbags``:   rosbags' rosbag2 reader + ``deserialize_cdr`` of every message;
* ``rs-bag replay``: end to end -- read, decode, the estimator (batch engine: gain sequence
  once, linear recursions), encode ~/state, ~/prediction, ~/model and write the output bag
  with the inputs copied (4 x 10^6 messages out);
* ``rs-bag replay --engine step`` on a prefix, for the per-message pipeline rate.

Generating the bag is part of the bench (to a temp dir). No asserts: it prints ratios.

    .venv/bin/python bench/bench_replay.py [--messages 1000000] [--repeat 2]
"""

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault('AMENT_PREFIX_PATH', os.path.dirname(os.path.dirname(sys.executable)))

from rs_estimator.bag.bag import BagWriter                     # noqa: E402
from rs_estimator.bag.record import stamp_columns              # noqa: E402
from rs_estimator.bag.replay import replay, variants           # noqa: E402

# model.dt is the bag's stamp step (make_bag: 1 ms), so that the batch engine applies
STAMP_STEP_NS = 1_000_000
CONFIG = {'model.dt': STAMP_STEP_NS / 1e9, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0],
          'model.D': [1.2],
          'filter.mode': 'rs', 'filter.theta': 0.5,
          'measurements.names': ['y'], 'measurements.y.topic': '/measurement',
          'measurements.y.type': 'geometry_msgs/msg/Vector3Stamped',
          'measurements.y.fields': ['vector.x']}


def make_bag(path, n, seed=0):
    from scipy.signal import lfilter
    rng = np.random.default_rng(seed)
    x = lfilter([1.0], [1.0, -0.9], rng.standard_normal(n))
    y = x + 1.2 * rng.standard_normal(n)
    st = 1_000_000_000 + np.arange(n, dtype=np.int64) * STAMP_STEP_NS
    with BagWriter(path, overwrite=True) as w:
        w.add_topic('/measurement', 'geometry_msgs/msg/Vector3Stamped')
        for a in range(0, n, 100_000):
            b = min(n, a + 100_000)
            c = stamp_columns(st[a:b], 'imu_link')
            c['vector.x'] = y[a:b]
            w.write_columns('/measurement', st[a:b], c)
            w.flush()


def bench_mcap_ros2(mcap_file):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    n = 0
    s = 0.0
    with open(mcap_file, 'rb') as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in r.iter_decoded_messages():
            s += msg.vector.x
            n += 1
    return n


def bench_mcap_raw(mcap_file):
    """The library's reader alone, no decode: what the numpy chunk path competes with."""
    from mcap.reader import make_reader
    n = 0
    with open(mcap_file, 'rb') as f:
        for _ in make_reader(f).iter_messages(log_time_order=False):
            n += 1
    return n


def bench_mcap_write(mcap_file, out_file):
    """The library's Writer.add_message per message (payloads as read): what the numpy
    chunk layout of the writer competes with."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    with open(mcap_file, 'rb') as f:
        msgs = [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(
            log_time_order=False)]
    t = time.perf_counter()
    with open(out_file, 'wb') as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start('ros2', 'bench')
        c = w.register_channel('/measurement', 'cdr', w.register_schema('x', 'ros2msg', b''))
        for lt, data in msgs:
            w.add_message(c, log_time=lt, data=data, publish_time=lt)
        w.finish()
    return time.perf_counter() - t, len(msgs)


def bench_ours_read(bag):
    """rs-bag's reader alone (the library's records, numpy inside chunks), no decode."""
    from rs_estimator.bag.bag import BagReader
    return sum(len(b) for _, _, b in BagReader(bag).blocks())


def bench_rosbags(bag):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    n = 0
    s = 0.0
    with Reader(bag) as r:
        for c, _, raw in r.messages():
            s += ts.deserialize_cdr(raw, c.msgtype).vector.x
            n += 1
    return n


def timed(fn, repeat):
    best = None
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        best = dt if best is None else min(best, dt)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--messages', type=int, default=1_000_000)
    ap.add_argument('--repeat', type=int, default=2)
    ap.add_argument('--step-prefix', type=int, default=20_000,
                    help='messages for the per-message (step engine) rate')
    args = ap.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix='rs_bench_replay_')
    try:
        bag = os.path.join(tmp, 'in')
        t = time.perf_counter()
        make_bag(bag, args.messages)
        t_make = time.perf_counter() - t
        mcap_file = next(Path(bag).glob('*.mcap'))
        size = mcap_file.stat().st_size
        print(f'bag: {args.messages} geometry_msgs/Vector3Stamped, {size / 1e6:.1f} MB '
              f'(written by rs-bag in {t_make:.2f} s, {args.messages / t_make:,.0f} msg/s)')
        vs = variants(CONFIG)
        # warm-up: imports (scipy, zstandard) and caches outside the timings
        small = os.path.join(tmp, 'small')
        make_bag(small, 1000)
        replay(small, vs, output=os.path.join(tmp, 'small_out'), progress=False,
               overwrite=True)
        bench_mcap_ros2(next(Path(small).glob('*.mcap')))
        bench_rosbags(small)

        rows = []
        dt, n = timed(lambda: bench_mcap_ros2(mcap_file), args.repeat)
        rows.append(('mcap_ros2 decode', dt, n))
        dt, n = timed(lambda: bench_rosbags(bag), args.repeat)
        rows.append(('rosbags deserialize', dt, n))
        dt, n = timed(lambda: bench_mcap_raw(mcap_file), args.repeat)
        rows.append(('mcap iter_messages (raw, no decode)', dt, n))
        dt, n = timed(lambda: bench_ours_read(bag), args.repeat)
        rows.append(('rs-bag read (raw, no decode)', dt, n))
        dt, n = bench_mcap_write(mcap_file, os.path.join(tmp, 'lib.mcap'))
        rows.append(('mcap Writer.add_message (zstd)', dt, n))
        t = time.perf_counter()
        make_bag(os.path.join(tmp, 'again'), args.messages)
        rows.append(('rs-bag write (BagWriter.write_columns, zstd)',
                     time.perf_counter() - t, args.messages))
        out = os.path.join(tmp, 'out')

        def ours_no_output():
            r = replay(bag, vs, progress=False)
            assert r.engine == 'batch'
            return r.input_messages
        dt, n = timed(ours_no_output, args.repeat)
        rows.append(('rs-bag replay (batch, no output bag)', dt, n))

        def ours():
            r = replay(bag, vs, output=out, progress=False, overwrite=True)
            assert r.engine == 'batch'
            return r.input_messages
        dt, n = timed(ours, args.repeat)
        out_size = sum(p.stat().st_size for p in Path(out).glob('*.mcap'))
        rows.append(('rs-bag replay (batch, +output bag)', dt, n))
        prefix = os.path.join(tmp, 'prefix')
        make_bag(prefix, args.step_prefix)
        dt, n = timed(lambda: replay(prefix, vs, output=os.path.join(tmp, 'pout'),
                                     engine='step', progress=False,
                                     overwrite=True).input_messages, 1)
        rows.append((f'rs-bag replay --engine step ({args.step_prefix} msgs)', dt, n))

        ref = rows[0][2] / rows[0][1]
        print(f'output bag: {out_size / 1e6:.1f} MB, 4 x {args.messages} messages')
        print()
        ref2 = rows[1][2] / rows[1][1]
        print(f'| {"path":<44} | {"s":>8} | {"msg/s":>12} | {"vs mcap_ros2":>12} | '
              f'{"vs rosbags":>10} |')
        print(f'|{"-" * 46}|{"-" * 10}|{"-" * 14}|{"-" * 14}|{"-" * 12}|')
        for name, dt, n in rows:
            rate = n / dt
            print(f'| {name:<44} | {dt:8.3f} | {rate:12,.0f} | {rate / ref:11.2f}x | '
                  f'{rate / ref2:9.2f}x |')
        print()
        print(f'(min of {args.repeat} runs each; the step row is one run; 2-core machine, '
              f'shared)')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == '__main__':
    main()

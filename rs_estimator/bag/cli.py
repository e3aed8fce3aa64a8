"""``rs-bag``: record, replay, play and inspect MCAP bags (rosbag2 layout).

    rs-bag info BAG
    rs-bag record sim OUT --config FILE [--steps N] [--seed S] [--set key=value ...]
    rs-bag record live OUT --topics /a /b [--duration S | --count N] [--estimator NODE]
                  [--use-sim-time]
    rs-bag replay BAG --config FILE [--compare kf,rs | --theta 0,0.1,0.5] [--output OUT]
                  [--plot DIR] [--engine auto|step|batch]
    rs-bag replay BAG BAG ... | DIR --config FILE [...] [--workers N | --scheduler ADDR]
    rs-bag play BAG [--rate F] [--loop] [--start-offset S] [--wait-for-subscribers S]

Exit status: 0 on success, 1 when the bag is damaged (after processing everything before
the damage), 2 on a usage or configuration error (missing topic, wrong type).
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional, Sequence

import yaml

from rs_estimator.bag.mcap_io import BagError


def _parse_value(text: str):
    return yaml.safe_load(text)


def _sim_config(path: Optional[str], sets: Sequence[str]):
    from rs_estimator.config import load_simulator_config, read_parameters
    raw = dict(read_parameters(path, 'gauss_markov_simulator')) if path else {}
    for s in sets:
        if '=' not in s:
            raise ValueError(f'--set expects key=value, got {s!r}')
        k, v = s.split('=', 1)
        raw[k.strip()] = _parse_value(v)
    return load_simulator_config(raw)


def _ns(t: int) -> str:
    return f'{int(t) // 1_000_000_000}.{int(t) % 1_000_000_000:09d}'


def cmd_info(args) -> int:
    """Topics, types, counts and times of every file; damage is reported and exits 1."""
    from rs_estimator.bag.bag import BagReader
    r = BagReader(args.bag)
    sums = r.file_summaries()
    ts = r.topics()
    meta = r.metadata or {}
    start = (meta.get('starting_time') or {}).get('nanoseconds_since_epoch')
    dur = (meta.get('duration') or {}).get('nanoseconds')
    if start is None:
        spans = [(s.start_time, s.end_time) for _, s, _ in sums if s is not None and
                 s.message_count]
        if spans:
            start = min(a for a, _ in spans)
            dur = max(b for _, b in spans) - start
    print(f'bag:       {args.bag}')
    print(f'files:     {", ".join(r.files)}')
    if meta:
        print(f'version:   {meta.get("version")} ({meta.get("storage_identifier", "mcap")})')
    elif r.storage != 'mcap':
        print(f'storage:   {r.storage}')
    if start is not None:
        print(f'start:     {_ns(start)} s')
        print(f'duration:  {_ns(dur or 0)} s')
    print(f'messages:  {sum(t.count for t in ts.values())}')
    print('topics:')
    width = max((len(t) for t in ts), default=0)
    for t in ts.values():
        note = ''
        if t.encoding != 'cdr':
            note = f'  ({t.encoding} encoding, not cdr: skipped)'
        elif t.kind in ('srv', 'action'):
            note = f'  ({t.kind} topic: skipped by replay and play)'
        elif t.kind == 'unknown':
            note = '  (not a message type: skipped)'
        print(f'  {t.name:<{width}}  {t.type:<36} {t.count:>9}{note}')
    damaged = [err for _, _, err in sums if err is not None]
    if len(r.files) > 1:
        print('per file:')
        for f, s, err in sums:
            n = s.message_count if s is not None else 0
            print(f'  {f}: {n} messages' + (' (damaged)' if err is not None else ''))
    for err in damaged:
        print(f'rs-bag: damaged: {err}', file=sys.stderr)
    if damaged and not args.lenient:
        return 1
    return 0


def cmd_record(args) -> int:
    if args.source == 'sim':
        from rs_estimator.bag.record import record_simulation
        cfg = _sim_config(args.config, args.set or [])
        steps = args.steps if args.steps is not None else cfg.steps
        if not steps:
            raise ValueError('give --steps (the config has simulator.steps = 0, unlimited)')
        meta = record_simulation(cfg, args.out, steps, seed=args.seed,
                                 start_time=args.start_time, overwrite=args.overwrite)
    else:
        from rs_estimator.bag.record import record_live
        if not args.topics:
            raise ValueError('record live needs --topics')
        meta = record_live(args.out, args.topics, duration=args.duration, count=args.count,
                           wait=args.wait, overwrite=args.overwrite,
                           estimators=args.estimator or ['rs_estimator'],
                           use_sim_time=args.use_sim_time)
    info = meta['rosbag2_bagfile_information'] if 'rosbag2_bagfile_information' in meta \
        else meta
    print(f'wrote {args.out}: {info["message_count"]} messages, '
          f'{info["duration"]["nanoseconds"] / 1e9:.3f} s')
    return 0


def _floats(text: str) -> List[float]:
    return [float(v) for v in text.split(',') if v.strip()]


def cmd_replay(args) -> int:
    from rs_estimator.bag import fleet
    if fleet.is_fleet(args.bag):           # many bags: rs_estimator/bag/fleet.py
        return fleet.cmd_replay_many(args)
    args.bag = args.bag[0]
    from rs_estimator.bag.replay import format_report, replay, variants
    vs = variants(args.config, compare=args.compare.split(',') if args.compare else None,
                  thetas=_floats(args.theta) if args.theta else None, node_name=args.node_name)
    res = replay(args.bag, vs, output=args.output, engine=args.engine,
                 progress=not args.quiet, truth_topic=args.truth_topic,
                 overwrite=args.overwrite,
                 parameter_events=not args.ignore_parameter_events)
    for w in res.warnings:
        print(f'rs-bag: warning: {w}', file=sys.stderr)
    print(format_report(res))
    if args.output:
        print(f'wrote {args.output}')
    if args.plot:
        from rs_estimator.bag.plot import plot_results
        truth = None
        if res.truth_steps:
            from rs_estimator.bag.replay import _join_truth, _truth_from
            from rs_estimator.bag.bag import BagReader
            parts = []
            try:
                for names, types, blk in BagReader(args.bag).blocks([res.truth_topic]):
                    _truth_from(names, types, blk, res.truth_topic, parts)
            except BagError:
                pass
            truth = _join_truth(parts)
        for p in plot_results(res.results, truth, args.plot,
                              list(vs[0].config.state_names)):
            print(f'wrote {p}')
    return 1 if res.error is not None else 0


def cmd_play(args) -> int:
    from rs_estimator.bag.play import play
    errors = []
    n = play(args.bag, rate=args.rate, loop=args.loop, start_offset=args.start_offset,
             topics=args.topics, clock=not args.no_clock,
             wait_for_subscribers=args.wait_for_subscribers, max_loops=args.max_loops,
             errors=errors)
    print(f'published {n} messages')
    return 1 if errors else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='rs-bag', description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest='command', required=True)

    s = sub.add_parser('info', help='topics, types, counts, duration')
    s.add_argument('bag')
    s.add_argument('--lenient', action='store_true',
                   help='exit 0 even when a file is damaged (the damage is still reported)')
    s.set_defaults(func=cmd_info)

    s = sub.add_parser('record', help='record the simulator offline, or live topics')
    s.add_argument('source', choices=('sim', 'live'))
    s.add_argument('out', help='bag directory to create')
    s.add_argument('--config', help='YAML with the simulator section (sim)')
    s.add_argument('--set', action='append', metavar='KEY=VALUE',
                   help='override a simulator parameter, e.g. simulator.seed=3 (sim)')
    s.add_argument('--steps', type=int, help='samples to simulate (sim)')
    s.add_argument('--seed', type=int, help='noise seed (sim; default simulator.seed)')
    s.add_argument('--start-time', type=float,
                   help='stamp of sample 0 in s (sim; default simulator.start_time or 1.0)')
    s.add_argument('--topics', nargs='+', help='topics to record (live)')
    s.add_argument('--duration', type=float, help='stop after this many seconds (live)')
    s.add_argument('--count', type=int, help='stop after this many messages (live)')
    s.add_argument('--wait', type=float, default=10.0,
                   help='seconds to wait for the publishers (live)')
    s.add_argument('--estimator', action='append', metavar='NODE',
                   help='estimator node whose outputs are recorded too (live; default '
                   'rs_estimator; repeat for several)')
    s.add_argument('--use-sim-time', action='store_true',
                   help='log times from /clock, which is recorded too (live)')
    s.add_argument('--force', '--overwrite', dest='overwrite', action='store_true',
                   help='replace an existing bag')
    s.set_defaults(func=cmd_record)

    s = sub.add_parser('replay', help='run the estimator over a bag as fast as possible')
    s.add_argument('bag', nargs='+', help='a bag; several bags or a directory of bags: one '
                   'summary row per bag and filter plus a total (rs_estimator.bag.fleet)')
    s.add_argument('--config', required=True, help='estimator ros__parameters YAML')
    s.add_argument('--node-name', default='rs_estimator',
                   help='section of the YAML, and the namespace of the output topics')
    g = s.add_mutually_exclusive_group()
    g.add_argument('--compare', help='filter modes to run side by side, e.g. kf,rs')
    g.add_argument('--theta', help='θ values to run side by side, e.g. 0,0.1,0.5')
    s.add_argument('--output', help='output bag: the inputs plus the estimate topics')
    s.add_argument('--plot', metavar='DIR', help='write PNGs of the estimates here')
    s.add_argument('--engine', default='auto', choices=('auto', 'step', 'batch'))
    s.add_argument('--truth-topic', help='ground truth (sensor_msgs/JointState); default: '
                   '/ground_truth or the one topic ending in ground_truth')
    s.add_argument('--quiet', action='store_true', help='no progress bar')
    s.add_argument('--ignore-parameter-events', action='store_true',
                   help="do not apply the node's recorded parameter changes "
                   '(/parameter_events) during the replay')
    s.add_argument('--force', '--overwrite', dest='overwrite', action='store_true',
                   help='replace an existing output bag')
    from rs_estimator import executor
    executor.add_arguments(s)                # many bags: the bags as chunks on Dask
    s.set_defaults(func=cmd_replay)

    s = sub.add_parser('play', help='publish a bag into the graph with /clock')
    s.add_argument('bag')
    s.add_argument('--rate', type=float, default=1.0)
    s.add_argument('--loop', action='store_true')
    s.add_argument('--max-loops', type=int, help='with --loop: stop after this many passes')
    s.add_argument('--start-offset', type=float, default=0.0, help='skip the first S seconds')
    s.add_argument('--topics', nargs='+', help='only these topics')
    s.add_argument('--no-clock', action='store_true', help='do not publish /clock')
    s.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                   help='wait up to S seconds for a subscriber on every topic')
    s.set_defaults(func=cmd_play)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BagError as exc:
        from rs_estimator.bag.bag import BagTopicError
        print(f'rs-bag: error: {_one_line(exc)}', file=sys.stderr)
        return 2 if isinstance(exc, BagTopicError) else 1
    except (ValueError, OSError, TimeoutError) as exc:
        print(f'rs-bag: error: {_one_line(exc)}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('rs-bag: interrupted', file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 -- a CLI never ends in a traceback
        print(f'rs-bag: internal error ({type(exc).__name__}): {_one_line(exc)}',
              file=sys.stderr)
        return 1


def _one_line(exc) -> str:
    return ' '.join(str(exc).split()) or type(exc).__name__


if __name__ == '__main__':
    sys.exit(main())

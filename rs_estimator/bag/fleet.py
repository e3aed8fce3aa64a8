"""``rs-bag replay`` of many bags: a flight-test campaign scored in one command.

    rs-bag replay BAG BAG ... | DIR --config FILE [--compare kf,rs | --theta 0,0.5]
                  [--workers N | --scheduler ADDRESS]

Each bag is one chunk for the executor (:mod:`rs_estimator.executor`: in process by default,
Dask workers with ``--workers`` / ``--scheduler``); a chunk replays its bag with
:func:`rs_estimator.bag.replay.replay`, exactly as ``rs-bag replay BAG`` does, and returns
one row per filter: messages, the steps with ground truth, W^m (2.7), the output error and
the measurements the pipeline rejected. The total row of a filter pools the bags: each
bag's W^m weighted by its number of terms (scored steps - 1), i.e. the cost over all the
bags' steps together, summed with ``math.fsum`` so the total does not depend on the order
the bags finished in. A bag that
cannot be read, or is damaged, is a row with its error; the others are still scored and
the exit status is 1.

A directory argument that is not itself a bag (no ``metadata.yaml``) stands for the bags
directly inside it: its sub-directories with a ``metadata.yaml`` and its ``.mcap`` files.
With Dask the workers must see the same paths (one machine, or a shared file system).
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from typing import List, Optional, Sequence

from rs_estimator import executor as executors


@dataclass(frozen=True)
class BagRow:
    """One filter over one bag (``bag`` is 'TOTAL' for the pooled row of a filter)."""

    bag: str
    label: str
    mode: str
    theta: float
    messages: int
    steps: int
    cost: Optional[float]
    output_error: Optional[float]
    rejected: int
    error: Optional[str] = None


@dataclass(frozen=True)
class FleetResult:
    rows: List[BagRow]              # per bag and filter, in the order the bags were given
    totals: List[BagRow]            # per filter
    failed: List[str]               # bags with an error
    seconds: float
    executor: str


def is_bag(path: str) -> bool:
    return (os.path.isdir(path) and os.path.isfile(os.path.join(path, 'metadata.yaml'))) or \
        (os.path.isfile(path) and path.endswith('.mcap'))


def find_bags(paths: Sequence[str]) -> List[str]:
    """The bags the arguments name (see the module doc), in the order given."""
    out = []
    for p in paths:
        if is_bag(p) or not os.path.isdir(p):
            out.append(p)              # a missing path is reported as that bag's error
            continue
        inside = sorted(os.path.join(p, n) for n in os.listdir(p))
        found = [q for q in inside if is_bag(q)]
        if not found:
            raise ValueError(f'{p}: no bags in this directory (sub-directories with '
                             'metadata.yaml, or .mcap files)')
        out.extend(found)
    if len(set(out)) != len(out):
        raise ValueError(f'a bag is named twice: {sorted({b for b in out if out.count(b) > 1})}')
    return out


def is_fleet(paths: Sequence[str]) -> bool:
    """More than one bag, or a directory of bags: the fleet form of ``rs-bag replay``."""
    return len(paths) > 1 or (os.path.isdir(paths[0]) and not is_bag(paths[0]))


def _replay_bag(shared, bag: str) -> List[BagRow]:
    """One chunk: the bag through every filter, one row each (its error in every row)."""
    from rs_estimator.bag.mcap_io import BagError
    from rs_estimator.bag.replay import replay
    variants_, engine, truth_topic = shared
    try:
        res = replay(bag, variants_, output=None, engine=engine, progress=False,
                     truth_topic=truth_topic)
    except (BagError, ValueError, OSError) as exc:
        return [BagRow(bag, v.label, v.config.filter.mode, float(v.config.filter.theta), 0, 0,
                       None, None, 0, f'{type(exc).__name__}: {exc}') for v in variants_]
    err = None if res.error is None else f'{type(res.error).__name__}: {res.error}'
    return [BagRow(bag, r.label, r.mode, float(r.theta), res.input_messages,
                   res.truth_steps if r.cost is not None else 0, r.cost, r.output_error,
                   int(r.diagnostics.get('rejected_total', 0)), err) for r in res.results]


def _total(rows: List[BagRow]) -> BagRow:
    """A filter over all bags: each bag's W^m (2.7) averages its steps k = 1..T, so it
    weighs by T = steps - 1, which makes the total the mean over every bag's terms."""
    scored = [r for r in rows if r.cost is not None and r.steps > 1]
    terms = sum(r.steps - 1 for r in scored)
    steps = sum(r.steps for r in scored)
    cost = math.fsum(r.cost * (r.steps - 1) for r in scored) / terms if terms else None
    oe = [r for r in scored if r.output_error is not None]
    oe_terms = sum(r.steps - 1 for r in oe)
    out = math.fsum(r.output_error * (r.steps - 1) for r in oe) / oe_terms \
        if oe_terms else None
    r0 = rows[0]
    return BagRow('TOTAL', r0.label, r0.mode, r0.theta, sum(r.messages for r in rows), steps,
                  cost, out, sum(r.rejected for r in rows),
                  None if all(r.error is None for r in rows) else
                  f'{sum(1 for r in rows if r.error)} bags with errors')


def replay_many(bags: Sequence[str], variants_, executor=None, engine: str = 'auto',
                truth_topic: Optional[str] = None, progress=None) -> FleetResult:
    """Every bag through every variant, one chunk per bag on ``executor``."""
    t0 = time.monotonic()
    executor = executors.InProcessExecutor() if executor is None else executor
    bags = list(bags)
    per_bag = {}
    for done, (i, rows, exc) in enumerate(executor.map_unordered(
            _replay_bag, bags, shared=(list(variants_), engine, truth_topic)), 1):
        if exc is not None:            # not a bag error (those are rows): the chunk itself
            rows = [BagRow(bags[i], v.label, v.config.filter.mode,
                           float(v.config.filter.theta), 0, 0, None, None, 0,
                           f'{type(exc).__name__}: {exc}') for v in variants_]
        per_bag[i] = rows
        if progress is not None:
            progress(done, len(bags))
    rows = [r for i in range(len(bags)) for r in per_bag[i]]
    totals = [_total([r for r in rows if r.label == v.label]) for v in variants_]
    failed = [bags[i] for i in range(len(bags)) if any(r.error for r in per_bag[i])]
    return FleetResult(rows, totals, failed, time.monotonic() - t0, executor.name)


def _g(v) -> str:
    return '-' if v is None else format(v, '.6g')


def format_fleet(res: FleetResult) -> str:
    width = max([len('bag')] + [len(r.bag) for r in res.rows])
    head = (f'{"bag":<{width}} {"filter":<14} {"mode":<4} {"theta":>8} {"messages":>9} '
            f'{"steps":>8} {"W^m (2.7)":>13} {"output err":>13} {"rejected":>8}  error')
    lines = [f'replayed {len(res.rows) // max(len(res.totals), 1)} bags in '
             f'{res.seconds:.2f} s ({res.executor})', head]
    for r in res.rows + res.totals:
        lines.append(f'{r.bag:<{width}} {r.label:<14} {r.mode:<4} {r.theta:>8.4g} '
                     f'{r.messages:>9d} {r.steps:>8d} {_g(r.cost):>13} '
                     f'{_g(r.output_error):>13} {r.rejected:>8d}  {r.error or ""}'.rstrip())
    return '\n'.join(lines)


class _Progress:
    def __init__(self, enabled: bool, stream=None):
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream

    def __call__(self, done: int, total: int):
        if not self.enabled:
            return
        filled = int(30 * done / max(1, total))
        self.stream.write(f'\rrs-bag replay [{"#" * filled}{"." * (30 - filled)}] '
                          f'{done}/{total} bags' + ('\n' if done == total else ''))
        self.stream.flush()


def cmd_replay_many(args) -> int:
    """The fleet form of ``rs-bag replay`` (called by rs_estimator.bag.cli)."""
    from rs_estimator.bag.replay import variants
    if args.output or args.plot:
        raise ValueError('--output and --plot take one bag; replay the bags one by one')
    bags = find_bags(args.bag)
    floats = [float(v) for v in args.theta.split(',') if v.strip()] if args.theta else None
    vs = variants(args.config, compare=args.compare.split(',') if args.compare else None,
                  thetas=floats, node_name=args.node_name)
    with executors.make_executor(getattr(args, 'workers', None),
                                 getattr(args, 'scheduler', None)) as ex:
        res = replay_many(bags, vs, executor=ex, engine=args.engine,
                          truth_topic=args.truth_topic, progress=_Progress(not args.quiet))
    print(format_fleet(res))
    if res.failed:
        print(f'rs-bag: error: {len(res.failed)} of {len(bags)} bags failed: '
              f'{", ".join(res.failed)}', file=sys.stderr)
        return 1
    return 0


__all__ = ['BagRow', 'FleetResult', 'cmd_replay_many', 'find_bags', 'format_fleet',
           'is_fleet', 'replay_many']

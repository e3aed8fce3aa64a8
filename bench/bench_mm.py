"""The multiple-model mode's step cost beside the KF's and the RS filter's, in one run.

Per message through :class:`rs_estimator.pipeline.Pipeline` (stamped Vector3Stamped
look-alikes, one sensor, scalar models): ``filter.mode`` kf, rs, and mm with a bank of M
models (static and IMM); and the library's :class:`MultipleModelFilter.step` alone, the
bank's own cost without the pipeline's step assembly, snapshots and estimate. Min over
``--repeat`` runs of ``--messages`` each. No asserts: it prints the table.

    .venv/bin/python bench/bench_mm.py [--messages 5000] [--repeat 3] [--json PATH]
"""

import argparse
import json
import os
import sys
import time
from types import SimpleNamespace as NS

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from rs_estimator.config import load_config                     # noqa: E402
from rs_estimator.model import ModelSet                         # noqa: E402
from rs_estimator.multiple_model import MultipleModelFilter      # noqa: E402
from rs_estimator.pipeline import Pipeline                      # noqa: E402


def _msg(stamp_ns, value):
    return NS(header=NS(stamp=NS(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)),
              vector=NS(x=value, y=0.0, z=0.0))


def config(mode, M=2, imm=False):
    p = {'model.dt': 0.01, 'model.A': [0.95], 'model.B': [0.3], 'model.C': [1.0],
         'model.D': [0.2], 'filter.mode': mode, 'filter.theta': 2.0 if mode == 'rs' else 0.0,
         'measurements.names': ['imu'], 'measurements.imu.topic': '/imu'}
    if mode == 'mm':
        names = [f'm{i}' for i in range(M)]
        p['mm.models.names'] = names
        for i, n in enumerate(names[1:], 1):
            p[f'mm.models.{n}.A'] = [0.95 - 0.25 * i / (M - 1)]
        if imm:
            stay = 1.0 - 1e-3
            Pi = np.full((M, M), (1.0 - stay) / (M - 1))
            np.fill_diagonal(Pi, stay)
            p['mm.switching'] = Pi.ravel().tolist()
    return load_config(p)


def time_pipeline(cfg, msgs, repeat):
    best = np.inf
    for _ in range(repeat):
        pipe = Pipeline(cfg)
        t = time.perf_counter()
        for stamp, m in msgs:
            pipe.on_measurement('/imu', m, stamp)
        best = min(best, time.perf_counter() - t)
    return best / len(msgs)


def time_bank(cfg, ys, repeat):
    mm = cfg.mm
    best = np.inf
    for _ in range(repeat):
        bank = MultipleModelFilter(ModelSet(mm.models, probabilities=mm.prior),
                                   switching=mm.switching)
        t = time.perf_counter()
        for y in ys:
            bank.step(y)
        best = min(best, time.perf_counter() - t)
    return best / len(ys)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--messages', type=int, default=5000)
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--quick', action='store_true', help='1000 messages, 2 runs')
    ap.add_argument('--json', help='write the rows here')
    a = ap.parse_args(argv)
    n, repeat = (1000, 2) if a.quick else (a.messages, a.repeat)
    rng = np.random.default_rng(0)
    values = rng.standard_normal(n)
    msgs = [(10 ** 9 + k * 10 ** 7, _msg(10 ** 9 + k * 10 ** 7, float(v)))
            for k, v in enumerate(values)]
    ys = [np.array([v]) for v in values]
    rows = []
    base = time_pipeline(config('kf'), msgs, repeat)
    for label, cfg in (('kf', config('kf')), ('rs θ=2', config('rs')),
                       ('mm static M=2', config('mm', 2)), ('mm IMM M=2', config('mm', 2, True)),
                       ('mm static M=4', config('mm', 4)), ('mm IMM M=4', config('mm', 4, True))):
        t = base if label == 'kf' else time_pipeline(cfg, msgs, repeat)
        row = {'filter': label, 'pipeline µs/msg': round(t * 1e6, 1),
               'x KF': round(t / base, 2)}
        if cfg.mm is not None:
            row['bank step alone µs'] = round(time_bank(cfg, ys, repeat) * 1e6, 1)
        rows.append(row)
    keys = ['filter', 'pipeline µs/msg', 'x KF', 'bank step alone µs']
    print('| ' + ' | '.join(keys) + ' |')
    print('|' + '---|' * len(keys))
    for r in rows:
        print('| ' + ' | '.join(str(r.get(k, '')) for k in keys) + ' |')
    if a.json:
        with open(a.json, 'w', encoding='utf-8') as f:
            json.dump({'rows': rows}, f)
    return 0


if __name__ == '__main__':
    sys.exit(main())

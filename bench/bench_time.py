"""Issue 13's time costs, measured in one run: the pipeline's per-message cost with the
history of steps on (time.history = 1 s) against history off (0), and the cost of one late
sample re-filtered from 1, 10 and 100 steps back (2-state model, one sensor, KF and RS).

Run: .venv/bin/python bench/bench_time.py  (prints a markdown table)
"""

import time

from rs_estimator.config import load_config
from rs_estimator.pipeline import Pipeline
from rs_estimator.plant import simulate

DT_NS = 10_000_000
T0 = 10 ** 9
BASE = {'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0], 'model.B': [0.001, 0.0, 0.0, 0.1],
        'model.C': [1.0, 0.0], 'model.D': [0.5], 'filter.Q': [1.0, 0.0, 0.0, 0.5],
        'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
        'measurements.pos.type': 'std_msgs/msg/Float64MultiArray',
        'measurements.pos.fields': ['data[0]']}


class Msg:
    __slots__ = ('data',)

    def __init__(self, v):
        self.data = [v]


def per_message(mode, history, n=20000):
    cfg = load_config(dict(BASE, **{'filter.mode': mode, 'filter.theta': 0.01 if mode == 'rs'
                                    else 0.0, 'time.history': history}))
    pipe = Pipeline(cfg)
    Y = simulate(cfg.model, n, seed=1).y[:, 0]
    msgs = [Msg(float(y)) for y in Y]
    t = time.perf_counter()
    for k, m in enumerate(msgs):
        pipe.on_measurement('/pos', m, T0 + k * DT_NS)
    return (time.perf_counter() - t) / n * 1e6


def refilter(mode, lag, reps=200):
    cfg = load_config(dict(BASE, **{'filter.mode': mode, 'filter.theta': 0.01 if mode == 'rs'
                                    else 0.0, 'time.history': 2.0}))
    pipe = Pipeline(cfg)
    n = 300
    Y = simulate(cfg.model, n + reps * (lag + 1) + 10, seed=2).y[:, 0]
    k = 0
    # steps with a hole `lag` steps back, filled late: each fill re-runs lag + 1 steps
    for k in range(n):
        pipe.on_measurement('/pos', Msg(float(Y[k])), T0 + k * DT_NS)
    total = 0.0
    for r in range(reps):
        hole = k + 1
        for j in range(hole + 1, hole + lag + 1):
            pipe.on_measurement('/pos', Msg(float(Y[j])), T0 + j * DT_NS)
        t = time.perf_counter()
        pipe.on_measurement('/pos', Msg(float(Y[hole])), T0 + hole * DT_NS)
        total += time.perf_counter() - t
        k = hole + lag
    assert pipe.diagnostics()['late_refiltered'] == reps
    return total / reps * 1e6


if __name__ == '__main__':
    print('| mode | per message, history 0 (µs) | per message, history 1 s (µs) | '
          're-filter lag 1 (µs) | lag 10 (µs) | lag 100 (µs) |')
    print('|---|---|---|---|---|---|')
    for mode in ('kf', 'rs'):
        a, b = per_message(mode, 0.0), per_message(mode, 1.0)
        r = [refilter(mode, lag) for lag in (1, 10, 100)]
        print(f'| {mode} | {a:.1f} | {b:.1f} | {r[0]:.0f} | {r[1]:.0f} | {r[2]:.0f} |')

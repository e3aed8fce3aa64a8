"""Issue 13 item 5: what the partial-step rule costs the adaptive estimator (Â, Ĉ plug-in).

Run: .venv/bin/python bench/partial_adaptation.py [T] [SEEDS]   (defaults 2000, 20; ~2 min)


Position every step, velocity every `div`-th (in order, no loss), KF driver, forgetting 1,
feedback off. The estimator's Â (estimate A, plant velocity decay 0.98 vs nominal 1.0) and
Ĉ (estimate C, plant = nominal: the error is the estimate's spread) after T steps, against the true
value; beside them the plug-in regressions an exact use of every measurement-updated step
would give (A pairs over all consecutive updated steps; C per row over the steps that have
the row), computed here from the same x̂_k."""
import sys
import numpy as np
from types import SimpleNamespace as NS
from rs_estimator.config import load_config
from rs_estimator.pipeline import Pipeline
from rs_estimator.plant import simulate
from rs_estimator.model import LinearGaussianModel

T = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
SEEDS = int(sys.argv[2]) if len(sys.argv) > 2 else 20
DT_NS = 10 ** 7
A_NOM = [1.0, 0.01, 0.0, 1.0]


def vec(stamp, x):
    return NS(header=NS(stamp=NS(sec=stamp // 10**9, nanosec=stamp % 10**9)),
              vector=NS(x=float(x), y=0.0, z=0.0))


def cfg(estimate, div):
    p = {'model.dt': 0.01, 'model.A': A_NOM, 'model.B': [0.001, 0.0, 0.0, 0.1],
         'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.0, 0.0, 0.2],
         'filter.mode': 'kf', 'measurements.names': ['pos', 'vel'],
         'measurements.vel.divisor': div,
         'adaptation.enabled': True, 'adaptation.driver': 'kf', 'adaptation.estimate': estimate,
         'adaptation.warmup': 10, 'adaptation.forgetting': 1.0}
    for n in ('pos', 'vel'):
        p[f'measurements.{n}.topic'] = '/' + n
        p[f'measurements.{n}.type'] = 'geometry_msgs/msg/Vector3Stamped'
        p[f'measurements.{n}.fields'] = ['vector.x']
    return load_config(p)


def run(estimate, div, seed):
    c = cfg(estimate, div)
    m = c.model
    A = np.array([[1.0, 0.01], [0.0, 0.98]]) if estimate == 'A' else m.A
    C = m.C
    plant = LinearGaussianModel(A, m.B, C, m.D)
    Y = simulate(plant, T, seed=seed).y
    p = Pipeline(c)
    X, rows = [], []
    for k in range(T):
        t = 10 ** 9 + k * DT_NS
        e = p.on_measurement('/pos', vec(t, Y[k, 0]), t)[-1]
        r = [0]
        if k % div == 0:
            e = p.on_measurement('/vel', vec(t, Y[k, 1]), t)[-1]
            r = [0, 1]
        X.append(e.x)
        rows.append(r)
    X = np.array(X)
    est = e.A_hat if estimate == 'A' else e.C_hat
    if estimate == 'A':     # every consecutive pair of measurement-updated steps
        J = X[1:].T @ X[:-1]
        Oa = X[:-1].T @ X[:-1]
        alt = J @ np.linalg.inv(Oa)
        true = A
    else:                   # each row over the steps that have it
        alt = np.zeros((2, 2))
        for i in range(2):
            ks = [k for k in range(T) if i in rows[k]]
            alt[i] = np.linalg.solve(X[ks].T @ X[ks], X[ks].T @ Y[ks, i])
        true = C
    if estimate == 'C':
        return np.abs(est - true).max(axis=1), np.abs(alt - true).max(axis=1)
    return np.abs(est - true).max(), np.abs(alt - true).max(), est, alt


for div in (1, 10):
    e = np.array([run('C', div, s) for s in range(SEEDS)])     # seeds x (est, alt) x rows
    print(f'C div {div:2d}: mean max|Ĉ_row - C_row|: estimator pos {e[:, 0, 0].mean():.4f} '
          f'vel {e[:, 0, 1].mean():.4f}; every step with the row pos {e[:, 1, 0].mean():.4f} '
          f'vel {e[:, 1, 1].mean():.4f}')
for div in (1, 10):
    errs = np.array([run('A', div, s)[:2] for s in range(SEEDS)])
    print(f'A div {div:2d}: mean max|Â - A|: estimator {errs[:, 0].mean():.4f}; every pair '
          f'of consecutive measurement-updated steps {errs[:, 1].mean():.4f}')

"""What ``rs-demo`` shows: the live table, the final summary, the ``--plot`` PNG (no ROS here).

:class:`DemoMonitor` is fed the demo graph's messages as arrays (ground truth x_k, each
filter's x̂_k and covariance, the RS estimator's Â) and matches estimates to the truth by
stamp, whichever arrives first. It keeps, per filter, the squared error over the last table
row and over the whole run:

- the table: time [s], samples, the true state with its units, each filter's RMS error per
  state over the last row's interval [state unit], the measured cost W^m (2.7) so far
  (mean over the matched steps of |x_k - x̂_k|², the sum over the states of their squared
  units), the ratio W^m(RS) / W^m(KF), and Â;
- the summary: W^m of KF and RS over the run and their ratio, Â against the simulator's A;
- the PNG: each state's truth with the RS estimate ±3σ and the KF estimate, and their errors
  with the ±3σ band, running W^m of both, Â's entries against the true A.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import numpy as np

KF, RS = 'kf_estimator', 'rs_estimator'
MAX_PENDING = 100000        # unmatched stamps kept per stream (a truth that never comes)


def _matrix_text(A) -> str:
    if A is None:
        return '-'
    A = np.atleast_2d(np.asarray(A, dtype=float))
    return '[' + '; '.join(' '.join(f'{v:.4f}' for v in row) for row in A) + ']'


def _label(name: str, unit: str) -> str:
    return f'{name} [{unit}]' if unit else name


class _Errors:
    """Squared errors of one filter: over the current row and the run (W^m (2.7))."""

    def __init__(self, n: int):
        self.window = np.zeros(n)
        self.window_count = 0
        self.total = np.zeros(n)
        self.count = 0

    def add(self, err: np.ndarray):
        sq = err * err
        self.window += sq
        self.total += sq
        self.window_count += 1
        self.count += 1

    def rms_window(self) -> np.ndarray:
        if not self.window_count:
            return np.full(self.window.shape, math.nan)
        return np.sqrt(self.window / self.window_count)

    def cost(self) -> float:
        return float(self.total.sum() / self.count) if self.count else math.nan

    def roll(self):
        self.window[:] = 0.0
        self.window_count = 0


class DemoMonitor:
    """Matches estimates to the truth by stamp; formats the table, summary and plot."""

    def __init__(self, names: Sequence[str], units: Sequence[str] = (), record: bool = False,
                 sigma: float = 3.0):
        self.names = list(names)
        n = len(self.names)
        self.units = list(units) if units else [''] * n
        if len(self.units) != n:
            raise ValueError(f'{len(self.units)} units for {n} states')
        self.record = record
        self.sigma = sigma
        self.errors = {KF: _Errors(n), RS: _Errors(n)}
        self.samples = 0
        self.A_hat = None
        self.latest_truth = None
        self._truth: Dict[int, np.ndarray] = {}
        self._pending: Dict[str, Dict[int, tuple]] = {KF: {}, RS: {}}
        self._t0: Optional[int] = None
        # recorded only with record=True (the --plot run)
        self.truth_log: List[tuple] = []                # (t, x)
        self.est_log: Dict[str, List[tuple]] = {KF: [], RS: []}   # (t, x, sd, err)
        self.model_log: List[tuple] = []                # (t, Â flat)

    # -- input ------------------------------------------------------------------------
    def _t(self, stamp: int) -> float:
        if self._t0 is None:
            self._t0 = stamp
        return (stamp - self._t0) / 1e9

    def on_truth(self, stamp: int, x) -> None:
        x = np.asarray(x, dtype=float)
        self.samples += 1
        self.latest_truth = x
        self._truth[stamp] = x
        if self.record:
            self.truth_log.append((self._t(stamp), x))
        for name, pending in self._pending.items():
            est = pending.pop(stamp, None)
            if est is not None:
                self._match(name, stamp, x, *est)
        if len(self._truth) > MAX_PENDING:
            for s in sorted(self._truth)[:MAX_PENDING // 2]:
                del self._truth[s]

    def on_state(self, name: str, stamp: int, x, P) -> None:
        x = np.asarray(x, dtype=float)
        truth = self._truth.get(stamp)
        if truth is None:
            pending = self._pending[name]
            pending[stamp] = (x, P)
            if len(pending) > MAX_PENDING:
                for s in sorted(pending)[:MAX_PENDING // 2]:
                    del pending[s]
            return
        self._match(name, stamp, truth, x, P)

    def on_model(self, stamp: int, A) -> None:
        self.A_hat = None if A is None else np.asarray(A, dtype=float)
        if self.record and A is not None:
            self.model_log.append((self._t(stamp), self.A_hat.ravel().copy()))

    def _match(self, name, stamp, truth, x, P):
        err = x - truth
        self.errors[name].add(err)
        if self.record:
            sd = np.sqrt(np.clip(np.diag(np.asarray(P, dtype=float)), 0.0, None))
            self.est_log[name].append((self._t(stamp), x, sd, err))

    # -- the table --------------------------------------------------------------------------
    def ratio(self) -> float:
        kf, rs = self.errors[KF].cost(), self.errors[RS].cost()
        return rs / kf if kf > 0 else math.nan

    def header(self) -> str:
        states = [_label(s, u) for s, u in zip(self.names, self.units)]
        w = [max(len(s), 15) for s in states]
        truth = ' '.join(f'{s:>{wi}}' for s, wi in zip(states, w))
        errs = ' '.join(f'{s:>{max(len(s), 17)}}' for s in states)
        top = (f'{"":>6} {"":>7}  {"true state":<{len(truth)}}  '
               f'{"RMS error over the row, KF | RS":<{len(errs)}}  '
               f'{"W^m (2.7) so far":<26}  adaptive estimate')
        cols = (f'{"t [s]":>6} {"samples":>7}  {truth}  {errs}  '
                f'{"KF":>8} {"RS":>8} {"RS/KF":>7}  Â')
        self._widths = w
        return top + '\n' + cols

    def row(self, t: float) -> str:
        """One table row (call :meth:`header` first); starts the next row's interval."""
        w = getattr(self, '_widths', [15] * len(self.names))
        x = self.latest_truth if self.latest_truth is not None else \
            np.full(len(self.names), math.nan)
        truth = ' '.join(f'{v:>{wi}.4f}' for v, wi in zip(x, w))
        kf, rs = self.errors[KF], self.errors[RS]
        pairs = []
        for i, s in enumerate(self.names):
            width = max(len(_label(s, self.units[i])), 17)
            pairs.append(f'{kf.rms_window()[i]:.4f} | {rs.rms_window()[i]:.4f}'.rjust(width))
        line = (f'{t:6.1f} {self.samples:7d}  {truth}  {" ".join(pairs)}  '
                f'{kf.cost():8.5f} {rs.cost():8.5f} {self.ratio():7.4f}  '
                f'{_matrix_text(self.A_hat)}')
        kf.roll()
        rs.roll()
        return line

    def summary(self, A_true) -> str:
        kf, rs = self.errors[KF], self.errors[RS]
        ratio = self.ratio()
        better = (1.0 - ratio) * 100.0
        text = (f'summary: {self.samples} samples; W^m (2.7) over the run: KF {kf.cost():.6g} '
                f'({kf.count} steps), RS {rs.cost():.6g} ({rs.count} steps), RS/KF '
                f'{ratio:.4f} (RS {abs(better):.1f} % {"lower" if better >= 0 else "higher"})')
        A_true = np.atleast_2d(np.asarray(A_true, dtype=float))
        if self.A_hat is not None:
            gap = float(np.max(np.abs(self.A_hat - A_true)))
            text += (f'; Â = {_matrix_text(self.A_hat)} vs the simulator\'s A = '
                     f'{_matrix_text(A_true)} (max |Â - A| {gap:.4g})')
        return text

    # -- the PNG ----------------------------------------------------------------------------
    def running_cost(self, name: str):
        """(t, W^m up to t) of one filter: the cumulative mean of |x_k - x̂_k|²."""
        log = self.est_log[name]
        if not log:
            return np.zeros(0), np.zeros(0)
        t = np.array([r[0] for r in log])
        sq = np.array([float(np.sum(r[3] ** 2)) for r in log])
        return t, np.cumsum(sq) / np.arange(1, len(sq) + 1)

    def plot(self, path: str, A_true, title: str = '') -> str:
        """The run as a PNG: estimates ±kσ against the truth, running W^m, Â vs A."""
        from rs_estimator.experiments.plotting import Line, Panel, save_panels

        k = self.sigma
        panels = []
        t_truth = [r[0] for r in self.truth_log]
        for i, (s, u) in enumerate(zip(self.names, self.units)):
            lines = [Line(t_truth, [r[1][i] for r in self.truth_log], 'truth', color='#2ca02c')]
            rs = self.est_log[RS]
            if rs:
                xs = np.array([r[1][i] for r in rs])
                sd = np.array([r[2][i] for r in rs])
                lines.append(Line([r[0] for r in rs], xs, f'RS x̂ ± {k:g}σ', color='#1f77b4',
                                  band=(xs - k * sd, xs + k * sd)))
            kf = self.est_log[KF]
            if kf:
                lines.append(Line([r[0] for r in kf], [r[1][i] for r in kf], 'KF x̂',
                                  style='--', color='#ff7f0e'))
            panels.append(Panel(f'{s}: estimates against the truth', 't [s]',
                                _label(s, u), lines))
            # the same at the scale of the error: the truth should stay inside the band
            err_lines = []
            if rs:
                err = np.array([r[3][i] for r in rs])
                err_lines.append(Line([r[0] for r in rs], err, f'RS x̂ - x, band ± {k:g}σ',
                                      color='#1f77b4', band=(-k * sd, k * sd)))
            if kf:
                err_lines.append(Line([r[0] for r in kf], [r[3][i] for r in kf], 'KF x̂ - x',
                                      style='--', color='#ff7f0e'))
            panels.append(Panel(f'{s}: estimation error', 't [s]', _label(f'{s} error', u),
                                err_lines, hlines=[(0.0, '_nolegend_', '-')]))
        cost_lines = []
        for name, label, color in ((KF, 'KF', '#ff7f0e'), (RS, 'RS', '#1f77b4')):
            t, w = self.running_cost(name)
            cost_lines.append(Line(t, w, f'W^m {label}', color=color))
        panels.append(Panel('running measured cost W^m (2.7)', 't [s]', 'W^m', cost_lines))
        A_true = np.atleast_2d(np.asarray(A_true, dtype=float))
        n = A_true.shape[0]
        a_lines, a_ref = [], []
        if self.model_log:
            t = [r[0] for r in self.model_log]
            values = np.array([r[1] for r in self.model_log])
            for j in range(values.shape[1]):
                a_lines.append(Line(t, values[:, j], f'Â[{j // n},{j % n}]'))
        for j, v in enumerate(A_true.ravel()):
            a_ref.append((float(v), 'true A (entries)' if j == 0 else '_nolegend_', ':'))
        panels.append(Panel('Â (adaptive estimate) against the simulator\'s A', 't [s]', 'Â',
                            a_lines, hlines=a_ref))
        return save_panels(path, panels, title=title or None, columns=2)

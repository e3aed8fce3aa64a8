"""The step grid of the model (2.1): which step k a measurement stamp belongs to.

The paper's filter is a recursion over samples taken every Δt = ``model.dt`` seconds. A
measurement stamped t belongs to step

    k = round((t - t_ref) / Δt_eff) + k_ref

where (k_ref, t_ref) is the grid's phase (the latest in-order sample's step and its fitted
time) and Δt_eff the tracked period. A stamp whose residual r = t - (t_ref + (k - k_ref)
Δt_eff) exceeds ``tolerance`` × Δt_eff is ``off_grid``: not used, and the tracker is left
untouched.

**Drift.** Real sensors run a little fast or slow against Δt: over 10^5 samples a 0.1 %
error is 100 steps, so a fixed grid would lose or duplicate steps. The grid follows it with
an alpha-beta (type-2) tracker of phase and period on the residuals of the accepted in-order
samples (r -> t_ref += α r, Δt_eff += β r / (k - k_ref)); the period is clamped to
±``MAX_DRIFT`` of Δt (a sensor further off is not this model's sensor) and a drift beyond
``WARN_DRIFT`` is reported. Late (out-of-order) samples use the grid but do not move it, so
the grid is a function of the in-order stamps only. Pure Python floats: one call per
message, where numpy's per-call overhead would dominate.
"""

from __future__ import annotations

from typing import Optional, Tuple

MAX_DRIFT = 0.05
"""The tracked period stays within ±5 % of Δt."""

WARN_DRIFT = 0.01
"""A tracked period more than 1 % off Δt is reported (diagnostics WARN)."""

ALPHA = 0.02
"""Phase gain: a stamp's residual moves the phase by this fraction."""

BETA = 2e-4
"""Period gain (per step of the residual's lever arm): small, so that stamp noise does not
move the period, large enough to follow 0.1 % drift within a few hundred samples."""


class TimeGrid:
    """Stamps (integer ns) -> step indices, with the phase and period tracked.

    ``locate(t)`` returns (k, residual_ns) without changing anything; ``accept(k, t)`` feeds
    an in-order sample to the tracker; ``time_of(k)`` is the grid time of step k (ns).
    Before the first :meth:`start` the grid has no origin (``started`` is False).
    """

    def __init__(self, dt: float, tolerance: float = 0.5):
        if not dt > 0.0:
            raise ValueError(f'dt={dt!r} must be > 0')
        if not 0.0 < tolerance <= 0.5:
            raise ValueError(f'tolerance={tolerance!r} must be in (0, 0.5]')
        # the nominal period in whole ns, as a sensor stamping t_0 + k round(1e9 Δt) has it
        self.dt_ns = float(round(float(dt) * 1e9))
        self.tolerance = float(tolerance)
        self.reset()

    def reset(self):
        self.started = False
        self.origin = 0               # integer ns: times are floats relative to it, since a
        self.k_ref = 0                # float holds an epoch stamp (~1.8e18 ns) to 256 ns only
        self.t_ref = 0.0
        self.period = self.dt_ns

    def start(self, t_ns: int):
        """Step 0 at ``t_ns``; the period back to Δt."""
        self.started = True
        self.origin = int(t_ns)
        self.k_ref = 0
        self.t_ref = 0.0
        self.period = self.dt_ns

    def locate(self, t_ns: int) -> Tuple[int, float]:
        """(k, residual in ns) of stamp ``t_ns``."""
        t = float(t_ns - self.origin)
        k = self.k_ref + int(round((t - self.t_ref) / self.period))
        return k, t - self.time_of_float(k)

    def on_grid(self, residual_ns: float) -> bool:
        return abs(residual_ns) <= self.tolerance * self.period

    def time_of_float(self, k: int) -> float:
        """The grid time of step k in ns after the origin."""
        return self.t_ref + (k - self.k_ref) * self.period

    def time_of(self, k: int) -> int:
        """The grid time of step k, in integer ns."""
        return self.origin + int(round(self.time_of_float(k)))

    def accept(self, k: int, t_ns: int):
        """An accepted in-order sample (k >= k_ref) at ``t_ns``: track phase and period."""
        if k < self.k_ref:
            return
        t_k = self.time_of_float(k)
        r = float(t_ns - self.origin) - t_k
        lever = k - self.k_ref
        self.t_ref = t_k + ALPHA * r
        if lever > 0:
            period = self.period + BETA * r / lever
            lo, hi = self.dt_ns * (1.0 - MAX_DRIFT), self.dt_ns * (1.0 + MAX_DRIFT)
            self.period = min(max(period, lo), hi)
        self.k_ref = k

    @property
    def drift_ppm(self) -> float:
        """(Δt_eff - Δt) / Δt in parts per million (> 0: the sensors' clock runs slow)."""
        return (self.period - self.dt_ns) / self.dt_ns * 1e6

    @property
    def drift_warning(self) -> Optional[str]:
        d = self.period / self.dt_ns - 1.0
        if abs(d) <= WARN_DRIFT:
            return None
        clamped = ' (clamped)' if abs(d) >= MAX_DRIFT * (1 - 1e-12) else ''
        return f'sample period {self.period / 1e9:.6g} s is {d * 100:+.3g} % off model.dt' \
            f'{clamped}'

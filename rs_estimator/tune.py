"""``rs-tune``: choose the risk parameter θ that minimises the expected estimator cost (2.5).

Reads a ModelSet 𝒜 -- models with prior probabilities P_𝒜, or intervals of uncertain
parameters sampled uniformly -- and the assumed model of the filter from YAML; sweeps θ on a
grid from 0 (the Kalman filter) up to just below :func:`rs_estimator.filters.existence_bound`
of the assumed model; estimates W(φ) = E_𝒜[W̄(φ)] (2.5) for each θ by Monte Carlo with the
batched engine (:mod:`rs_estimator.montecarlo`, common random numbers across θ) and reports
the minimiser with its confidence interval beside the KF's cost. Writes a PNG of W against θ
and a ``ros__parameters`` YAML for the estimator node with the chosen θ. The sweep's chunks
run in process, or on Dask with ``--workers N`` / ``--scheduler ADDRESS`` (same result bit for
bit); a chunk that fails is named by its seed range, what finished is saved (``--save-sweep``
or rs_tune_partial.npz) and the exit status is 1.

Input YAML (see config/tune_example1.yaml)::

    assumed: {A: 0.9, B: 1.0, C: 1.0, D: 1.2}      # the filter's model (2.1)
    models:                                         # 𝒜 with P_𝒜 ...
      - {name: A=0.8, probability: 1, A: 0.8, B: 1, C: 1, D: 1}
    uncertain:                                      # ... or sampled intervals
      base: {A: 0.9, B: 1, C: 1, D: 1}
      A: {low: 0.8, high: 1.0}
      count: 30
      seed: 0
    Q: 1.0                      # risk weight; filter prior: filter: {x0: 0, P0: 1}
    plant: {x0: 0}              # or plant: {prior: {mean: 0, cov: 1}}
    T: 1000
    seeds: 200                  # or [start, stop)
    theta: {points: 21, max: auto, margin: 0.98}

Matrices are scalars, lists (a column; C a row) or nested lists; ``process_cov`` and
``measurement_cov`` may replace B and D. Probabilities are normalised to sum to 1.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import yaml

from rs_estimator import executor as executors
from rs_estimator.errors import RsEstimatorError
from rs_estimator.filters import existence_bound
from rs_estimator.model import LinearGaussianModel, ModelError, ModelSet
from rs_estimator.montecarlo import SweepIncomplete, SweepResult, merge_all, run_sweep


class TuneError(RsEstimatorError, ValueError):
    """The tuning configuration is invalid (names the key and the value)."""


_MATRIX_KEYS = ('A', 'B', 'C', 'D', 'G')


def model_from_mapping(d, where: str) -> LinearGaussianModel:
    """A model from {A, B|process_cov, C, D|measurement_cov, G}."""
    if not isinstance(d, dict):
        raise TuneError(f'{where} must be a mapping of matrices, got {d!r}')
    unknown = set(d) - set(_MATRIX_KEYS) - {'process_cov', 'measurement_cov', 'name',
                                            'probability'}
    if unknown:
        raise TuneError(f'{where} has unknown keys {sorted(unknown)}')
    try:
        if 'process_cov' in d or 'measurement_cov' in d:
            return LinearGaussianModel.from_covariances(
                d['A'], d.get('process_cov', d.get('B')), d['C'],
                d.get('measurement_cov', d.get('D')), d.get('G'))
        return LinearGaussianModel(d['A'], d['B'], d['C'], d['D'], d.get('G'))
    except KeyError as exc:
        raise TuneError(f'{where} is missing {exc.args[0]}') from exc
    except ModelError as exc:
        raise TuneError(f'{where}: {exc}') from exc


def _sample_models(spec) -> ModelSet:
    """Uniform samples of the uncertain parameters: ``X: {low, high}`` per matrix X."""
    base = dict(spec.get('base') or {})
    count = int(spec.get('count', 20))
    if count < 1:
        raise TuneError(f'uncertain.count must be >= 1, got {count}')
    rng = np.random.default_rng(int(spec.get('seed', 0)))
    intervals = {}
    for key, value in spec.items():
        if key in ('base', 'count', 'seed'):
            continue
        if key not in _MATRIX_KEYS + ('process_cov', 'measurement_cov'):
            raise TuneError(f'uncertain.{key} is not a model matrix')
        if not isinstance(value, dict) or set(value) != {'low', 'high'}:
            raise TuneError(f'uncertain.{key} must be {{low: ..., high: ...}}, got {value!r}')
        low = np.asarray(value['low'], dtype=float)
        high = np.asarray(value['high'], dtype=float)
        if low.shape != high.shape or np.any(high < low):
            raise TuneError(f'uncertain.{key}: need low <= high of one shape, got {value!r}')
        intervals[key] = (low, high)
    if not intervals:
        raise TuneError('uncertain: no parameter intervals given')
    models, names = [], []
    for i in range(count):
        d = dict(base)
        label = []
        for key, (low, high) in intervals.items():
            v = low + (high - low) * rng.random(low.shape)
            d[key] = v.tolist()
            label.append(f'{key}={np.array2string(v, precision=4)}')
        models.append(model_from_mapping(d, f'uncertain sample {i}'))
        names.append(', '.join(label))
    return ModelSet(models, names=names)


@dataclass(frozen=True)
class TuneProblem:
    assumed: LinearGaussianModel
    models: ModelSet
    Q: np.ndarray
    filter_x0: np.ndarray
    filter_P0: np.ndarray
    plant_x0: Optional[np.ndarray]
    plant_prior: Optional[tuple]
    T: int
    seeds: tuple
    points: int
    theta_max: Optional[float]
    margin: float
    dt: float = 0.01              # the sample period model.dt of the node it configures (s)


def load_problem(path_or_mapping) -> TuneProblem:
    if isinstance(path_or_mapping, dict):
        doc = path_or_mapping
    else:
        with open(path_or_mapping) as fh:
            doc = yaml.safe_load(fh)
    if not isinstance(doc, dict):
        raise TuneError(f'the tuning file must be a mapping, got {type(doc).__name__}')
    if 'assumed' not in doc:
        raise TuneError('the tuning file needs an "assumed" model')
    assumed = model_from_mapping(doc['assumed'], 'assumed')
    n = assumed.n_states
    if ('models' in doc) == ('uncertain' in doc):
        raise TuneError('give exactly one of "models" (with probabilities) or "uncertain"')
    if 'models' in doc:
        entries = doc['models']
        if not isinstance(entries, list) or not entries:
            raise TuneError(f'models must be a non-empty list, got {entries!r}')
        models = [model_from_mapping(e, f'models[{i}]') for i, e in enumerate(entries)]
        probs = np.array([float(e.get('probability', 1.0)) for e in entries])
        if np.any(probs < 0) or probs.sum() <= 0:
            raise TuneError(f'models: probabilities must be >= 0 and not all 0, got '
                            f'{probs.tolist()}')
        names = [str(e.get('name', f'model{i}')) for i, e in enumerate(entries)]
        try:
            mset = ModelSet(models, probs / probs.sum(), names)
        except ModelError as exc:
            raise TuneError(f'models: {exc}') from exc
    else:
        mset = _sample_models(doc['uncertain'])
    if (mset.models[0].n_states, mset.models[0].n_outputs) != (n, assumed.n_outputs):
        raise TuneError('the models and the assumed model differ in N or P')

    def mat(value, default, name):
        if value is None:
            return default
        a = np.asarray(value, dtype=float)
        a = a.reshape(n, n) if a.size == n * n else None
        if a is None:
            raise TuneError(f'{name} must have {n * n} entries, got {value!r}')
        return a

    Q = mat(doc.get('Q'), np.eye(n), 'Q')
    filt = doc.get('filter') or {}
    fx0 = np.zeros(n) if filt.get('x0') is None else \
        np.asarray(filt['x0'], dtype=float).reshape(n)
    fP0 = mat(filt.get('P0'), np.eye(n), 'filter.P0')
    plant = doc.get('plant') or {}
    px0 = None if plant.get('x0') is None else np.asarray(plant['x0'], dtype=float).reshape(n)
    prior = plant.get('prior')
    pprior = None if prior is None else (np.asarray(prior['mean'], dtype=float).reshape(n),
                                         mat(prior['cov'], None, 'plant.prior.cov'))
    seeds = doc.get('seeds', 100)
    if isinstance(seeds, int):
        seeds = (0, seeds)
    if not (isinstance(seeds, (list, tuple)) and len(seeds) == 2 and seeds[1] > seeds[0] >= 0):
        raise TuneError(f'seeds must be a count or [start, stop), got {seeds!r}')
    th = doc.get('theta') or {}
    tmax = th.get('max', 'auto')
    tmax = None if tmax in (None, 'auto') else float(tmax)
    T = int(doc.get('T', 1000))
    if T < 2:
        raise TuneError(f'T must be >= 2, got {T}')
    points = int(th.get('points', 21))
    if points < 2:
        raise TuneError(f'theta.points must be >= 2, got {points}')
    margin = float(th.get('margin', 0.98))
    if not 0 < margin <= 1:
        raise TuneError(f'theta.margin must be in (0, 1], got {margin}')
    dt = doc.get('dt', 0.01)
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0:
        raise TuneError(f'dt must be a sample period > 0 (s), got {dt!r}')
    return TuneProblem(assumed=assumed, models=mset, Q=Q, filter_x0=fx0, filter_P0=fP0,
                       plant_x0=px0, plant_prior=pprior, T=T, seeds=tuple(seeds),
                       points=points, theta_max=tmax, margin=margin, dt=float(dt))


def theta_grid(problem: TuneProblem) -> np.ndarray:
    """0 .. margin × existence bound (or theta.max if smaller), ``points`` values."""
    bound = existence_bound(problem.assumed, problem.Q, problem.filter_P0)
    top = problem.margin * bound if math.isfinite(bound) else math.inf
    if problem.theta_max is not None:
        top = min(top, problem.theta_max)
    if not math.isfinite(top):
        raise TuneError('the existence bound is infinite: set theta.max')
    return np.linspace(0.0, top, problem.points)


@dataclass(frozen=True)
class TuneResult:
    thetas: np.ndarray
    W: np.ndarray
    se: np.ndarray
    W_kf: float
    se_kf: float
    best: int
    rs_better: np.ndarray
    sweep: SweepResult

    @property
    def theta(self) -> float:
        return float(self.thetas[self.best])


def tune(problem: TuneProblem, thetas: Optional[np.ndarray] = None, seeds=None,
         progress=None, executor=None, chunk_runs=None, models_per_chunk=None
         ) -> TuneResult:
    """Sweep the θ grid on ``executor`` (default in process; see :mod:`rs_estimator.executor`)
    and pick the minimiser; the result is the same on any executor and any chunking."""
    thetas = theta_grid(problem) if thetas is None else np.asarray(thetas, dtype=float)
    seeds = range(*problem.seeds) if seeds is None else seeds
    sweep = run_sweep(problem.assumed, problem.models, thetas, seeds, problem.T,
                      prior=problem.plant_prior, x0=problem.plant_x0, Q=problem.Q,
                      filter_x0=problem.filter_x0, filter_P0=problem.filter_P0,
                      keep_runs=False, progress=progress, executor=executor,
                      chunk_runs=chunk_runs, models_per_chunk=models_per_chunk)
    return result_from_sweep(sweep)


def result_from_sweep(sweep: SweepResult) -> TuneResult:
    W, se = sweep.expected_cost()
    W, se = W[0], se[0]
    Wk, sek = sweep.kf_expected_cost()
    ok = sweep.admissible[0] & np.isfinite(W)
    best = int(np.flatnonzero(ok)[np.argmin(W[ok])])
    better = sweep.rs_better_fraction()[0] @ sweep.probabilities
    return TuneResult(thetas=sweep.thetas, W=W, se=se, W_kf=float(Wk[0]), se_kf=float(sek[0]),
                      best=best, rs_better=better, sweep=sweep)


def node_parameters(problem: TuneProblem, theta: float, node_name: str = 'rs_estimator'):
    """A ``ros__parameters`` mapping for the estimator node (names of rs_estimator.config)."""
    m = problem.assumed

    def flat(a):
        return [float(v) for v in np.asarray(a, dtype=float).ravel()]

    params = {
        'model.dt': problem.dt,
        'model.A': flat(m.A), 'model.B': flat(m.B), 'model.C': flat(m.C),
        'model.D': flat(m.D),
        'filter.mode': 'rs', 'filter.theta': float(theta), 'filter.Q': flat(problem.Q),
        'filter.x0': flat(problem.filter_x0), 'filter.P0': flat(problem.filter_P0),
    }
    if m.G is not None:
        params['model.G'] = flat(m.G)
    if 1 < m.n_outputs <= 3:
        params['measurements.y.fields'] = ['vector.x', 'vector.y', 'vector.z'][:m.n_outputs]
    return {node_name: {'ros__parameters': params}}


def write_plot(result: TuneResult, path: str):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ok = result.sweep.admissible[0]
    th, W, se = result.thetas[ok], result.W[ok], result.se[ok]
    ax.fill_between(th, W - 1.96 * se, W + 1.96 * se, alpha=0.25, label='95% CI')
    ax.plot(th, W, marker='o', ms=3, label='W(φ), RS filter')
    ax.axhline(result.W_kf, color='k', ls='--', lw=1, label='W(KF)')
    ax.axvline(result.theta, color='r', lw=1, label=f'θ* = {result.theta:.4g}')
    ax.set_xlabel('θ')
    ax.set_ylabel('expected estimator cost W(φ) (2.5)')
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


class _Progress:
    def __init__(self, stream=None, width: int = 30):
        self.stream = sys.stderr if stream is None else stream
        self.width = width

    def __call__(self, done: int, total: int):
        filled = int(self.width * done / max(1, total))
        self.stream.write(f'\rrs-tune [{"#" * filled}{"." * (self.width - filled)}] '
                          f'{done}/{total} chunks')
        if done == total:
            self.stream.write('\n')
        self.stream.flush()


def report(result: TuneResult, out=None):
    out = sys.stdout if out is None else out
    print(f'{"theta":>12} {"W(phi)":>12} {"95% CI":>27} {"P(RS<KF)":>9}', file=out)
    for i, th in enumerate(result.thetas):
        if not result.sweep.admissible[0, i]:
            print(f'{th:12.6g} {"inadmissible":>12}', file=out)
            continue
        lo, hi = result.W[i] - 1.96 * result.se[i], result.W[i] + 1.96 * result.se[i]
        mark = '  <- min' if i == result.best else ''
        print(f'{th:12.6g} {result.W[i]:12.6g} [{lo:12.6g}, {hi:12.6g}] '
              f'{result.rs_better[i]:9.3f}{mark}', file=out)
    b = result.best
    print(f'\nbest theta = {result.theta:.6g}: W = {result.W[b]:.6g} '
          f'(95% CI {result.W[b] - 1.96 * result.se[b]:.6g} .. '
          f'{result.W[b] + 1.96 * result.se[b]:.6g})', file=out)
    print(f'Kalman filter: W = {result.W_kf:.6g} (95% CI '
          f'{result.W_kf - 1.96 * result.se_kf:.6g} .. {result.W_kf + 1.96 * result.se_kf:.6g})'
          f'; change {100 * (result.W[b] / result.W_kf - 1):+.2f}%', file=out)
    print(f'({result.sweep.n_seeds} seeds x {len(result.sweep.model_names)} models, '
          f'T = {result.sweep.T})', file=out)


def mm_expected_cost(problem: TuneProblem, seeds=None, switching=None, executor=None,
                     progress=None):
    """W(φ) (2.5) of the multiple-model bank over ``problem.models`` (their priors as the
    bank's) on the sweep's records (:func:`rs_estimator.multiple_model.mm_sweep`), its
    chunks on ``executor`` (default in process; the same result on any)."""
    from rs_estimator.multiple_model import mm_sweep
    seeds = range(*problem.seeds) if seeds is None else seeds
    return mm_sweep(problem.models, problem.models, seeds, problem.T, x0=problem.plant_x0,
                    prior=problem.plant_prior, filter_x0=problem.filter_x0,
                    filter_P0=problem.filter_P0, switching=switching, executor=executor,
                    progress=progress)


def report_mm(problem: TuneProblem, result: TuneResult, out=None, executor=None,
              progress=None):
    out = sys.stdout if out is None else out
    mm = mm_expected_cost(problem, result.sweep.seeds.tolist(), executor=executor,
                          progress=progress)
    W, se = mm.expected_cost()
    b = result.best
    print(f'multiple-model bank over the {len(problem.models)} models: W = {W:.6g} (95% CI '
          f'{W - 1.96 * se:.6g} .. {W + 1.96 * se:.6g}); RS at θ* {result.W[b]:.6g}, KF '
          f'{result.W_kf:.6g}', file=out)
    return mm


PARTIAL_SWEEP = 'rs_tune_partial.npz'


def _incomplete(exc: SweepIncomplete, path: str) -> int:
    """Chunks raised: name their seed ranges, save what finished, say how to resume."""
    print(f'rs-tune: {exc}', file=sys.stderr)
    if exc.partial is not None:
        exc.partial.save(path)
        print(f'rs-tune: the {exc.partial.n_seeds} seeds that finished are saved in {path}',
              file=sys.stderr)
    for label, _ in exc.failures:
        a, b = label.split()[-1].split('..')
        print(f'rs-tune: resume with --seeds {a}:{int(b) + 1} --save-sweep PART.npz, then '
              f'--merge {path} PART.npz ...', file=sys.stderr)
    return 1


def _seed_range(text: str):
    try:
        a, b = text.split(':')
        return int(a), int(b)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f'seeds must be START:STOP, got {text!r}') from exc


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='rs-tune', description=__doc__.splitlines()[0])
    parser.add_argument('config', help='tuning YAML (assumed model, ModelSet, T, seeds, θ grid)')
    parser.add_argument('--seeds', type=_seed_range, help='seed range START:STOP (overrides)')
    parser.add_argument('--T', type=int, help='samples per run (overrides)')
    parser.add_argument('--points', type=int, help='θ grid points (overrides)')
    parser.add_argument('--output', '-o', default='rs_tune_params.yaml',
                        help='ros__parameters YAML for the node (default %(default)s)')
    parser.add_argument('--plot', default='rs_tune.png', help='PNG of W against θ; "" none')
    parser.add_argument('--node-name', default='rs_estimator')
    parser.add_argument('--save-sweep', help='also save the sweep (.npz) to merge with others')
    parser.add_argument('--merge', nargs='+', metavar='NPZ',
                        help='no sweep: merge saved sweeps (disjoint seed ranges) and report')
    parser.add_argument('--chunk-runs', type=int, metavar='N',
                        help='seeds per chunk (default: seeds / 8, from 128 to 1024); the '
                             'result does not depend on it')
    parser.add_argument('--models-per-chunk', type=int, metavar='M',
                        help='also cut the ModelSet into groups of M models per chunk (more '
                             'chunks for many workers); the result does not depend on it')
    parser.add_argument('--mm', action='store_true',
                        help='also score the Bayesian multiple-model bank over the same '
                             'ModelSet (one KF per model, posterior model probabilities) on '
                             'the same seeds: W(φ) beside the KF\'s and the RS filter\'s')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    executors.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        problem = load_problem(args.config)
        changes = {}
        if args.seeds:
            changes['seeds'] = args.seeds
        if args.T:
            changes['T'] = args.T
        if args.points:
            changes['points'] = args.points
        if changes:
            problem = TuneProblem(**{**problem.__dict__, **changes})
        for opt in ('chunk_runs', 'models_per_chunk'):
            if getattr(args, opt) is not None and getattr(args, opt) < 1:
                raise TuneError(f'--{opt.replace("_", "-")} must be >= 1, got '
                                f'{getattr(args, opt)}')
        if args.mm and args.merge:
            raise TuneError('--mm needs the seeds: not with --merge')
        if args.merge:
            result = result_from_sweep(merge_all([SweepResult.load(p) for p in args.merge]))
            report(result)
        else:
            with executors.make_executor(args.workers, args.scheduler) as ex:
                result = tune(problem, progress=None if args.quiet else _Progress(),
                              executor=ex, chunk_runs=args.chunk_runs,
                              models_per_chunk=args.models_per_chunk)
                report(result)
                if args.mm:          # the bank's chunks on the same executor
                    report_mm(problem, result, executor=ex,
                              progress=None if args.quiet else _Progress())
    except SweepIncomplete as exc:
        return _incomplete(exc, args.save_sweep or PARTIAL_SWEEP)
    except executors.ChunkError as exc:      # the bank's: the sweep is reported above
        print(f'rs-tune: {exc}', file=sys.stderr)
        return 1
    except (TuneError, executors.ExecutorError, OSError, yaml.YAMLError) as exc:
        print(f'rs-tune: {exc}', file=sys.stderr)
        return 2
    if args.save_sweep:
        result.sweep.save(args.save_sweep)
    if args.plot:
        write_plot(result, args.plot)
        print(f'plot: {args.plot}')
    if args.output:
        from rs_estimator.config import ConfigError, load_config
        params = node_parameters(problem, result.theta, args.node_name)
        try:    # the node's own loader: what is written is what the node accepts
            load_config(params, args.node_name)
        except ConfigError as exc:
            print(f'rs-tune: the node parameters are invalid: {exc}', file=sys.stderr)
            return 2
        with open(args.output, 'w') as fh:
            fh.write(f'# rs-tune: θ minimising W(φ) (2.5) over {result.sweep.n_seeds} seeds\n')
            yaml.safe_dump(params, fh, sort_keys=False)
        print(f'node parameters: {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

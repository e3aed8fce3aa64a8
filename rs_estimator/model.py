"""Gauss-Markov linear models (eq. 2.1) and sets of models (Section 2.1.1).

The plant, with the optional known input that the paper leaves out::

    x[k+1] = A x[k] + G u[k] + B w[k+1],    w ~ N(0, I_M)
    y[k]   = C x[k] + D v[k],               v ~ N(0, I_L)

B and D are noise *input matrices*; the filters of Theorem 1 use the covariances BB' and DD'
(:attr:`LinearGaussianModel.BBt`, :attr:`LinearGaussianModel.DDt`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np

from rs_estimator.errors import RsEstimatorError


class ModelError(RsEstimatorError, ValueError):
    """A model matrix has the wrong shape or violates a required property."""


class ThetaError(ModelError):
    """θ is not a finite number >= 0 (the existence condition of Theorem 1 is checked apart,
    by :func:`rs_estimator.filters.existence_bound` and the filters' steps)."""


def check_theta(theta, name: str = 'theta') -> float:
    """θ as a float, or :class:`ThetaError` naming ``name`` and the value: the one place θ
    is validated (the filters, the pipeline, the configuration and the tools call it)."""
    try:
        value = float(theta)
    except (TypeError, ValueError) as exc:
        raise ThetaError(f'{name} must be a number, got {theta!r}') from exc
    if not math.isfinite(value) or value < 0.0:
        raise ThetaError(f'{name} must be finite and >= 0, got {theta!r}')
    return value


def as_record(Y, n_outputs: Optional[int] = None, where: str = 'Y',
              finite: bool = False) -> np.ndarray:
    """A record of measurements as a (T, P) float array (a 1-D Y is one output), checked
    against the model's P and, with ``finite``, refused if it holds a NaN or inf."""
    Y = np.asarray(Y, dtype=float)
    if Y.ndim == 1:
        Y = Y.reshape(-1, 1)
    if Y.ndim != 2:
        raise ValueError(f'{where} must be (T, P), got shape {Y.shape}')
    if n_outputs is not None and Y.shape[1] != n_outputs:
        raise ValueError(f'{where} has shape {Y.shape}, the model has P={n_outputs} outputs')
    if finite and not np.all(np.isfinite(Y)):
        raise ValueError(f'{where} has non-finite entries')
    return Y


def as_records(Y, where: str) -> np.ndarray:
    """Many records (S, T, P) as floats, refused if any holds a NaN or inf."""
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 3:
        raise ValueError(f'Y must be (S, T, P), got shape {Y.shape}')
    if not np.all(np.isfinite(Y)):
        raise ValueError(f'{where}: Y has non-finite entries')
    return Y


def as_matrix(name: str, value, rows: Optional[int] = None, cols: Optional[int] = None,
              vector_as: str = 'column') -> np.ndarray:
    """Return ``value`` as a finite, read-only 2-D float array, or raise :class:`ModelError`.

    Scalars become 1x1; a 1-D array becomes a column (``vector_as='column'``) or a row
    (``vector_as='row'``), which is how the paper writes B, D (columns) and C (a row).
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f'{name} must be numeric, got {value!r}') from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1) if vector_as == 'column' else arr.reshape(1, -1)
    elif arr.ndim != 2:
        raise ModelError(f'{name} must be a scalar, vector or matrix, got shape {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ModelError(f'{name} has non-finite entries: {arr.tolist()}')
    if rows is not None and arr.shape[0] != rows:
        raise ModelError(f'{name} has shape {arr.shape}, expected {rows} rows')
    if cols is not None and arr.shape[1] != cols:
        raise ModelError(f'{name} has shape {arr.shape}, expected {cols} columns')
    arr.setflags(write=False)
    return arr


def check_symmetric(name: str, M: np.ndarray, definite: bool = True, rtol: float = 1e-9):
    """Raise :class:`ModelError` unless ``M`` is symmetric positive (semi-)definite."""
    if M.shape[0] != M.shape[1]:
        raise ModelError(f'{name} must be square, got shape {M.shape}')
    scale = max(1.0, float(np.max(np.abs(M))))
    if not np.allclose(M, M.T, rtol=0.0, atol=rtol * scale):
        raise ModelError(f'{name} must be symmetric, got {M.tolist()}')
    eig_min = float(np.min(np.linalg.eigvalsh(0.5 * (M + M.T))))
    if definite and eig_min <= 0.0:
        raise ModelError(
            f'{name} must be positive definite, smallest eigenvalue {eig_min:.6g}: {M.tolist()}')
    if not definite and eig_min < -rtol * scale:
        raise ModelError(
            f'{name} must be positive semi-definite, smallest eigenvalue {eig_min:.6g}')


def covariance_factor(name: str, cov) -> np.ndarray:
    """A square factor F with F F' = cov, for a symmetric positive semi-definite ``cov``."""
    S = as_matrix(name, cov)
    check_symmetric(name, S, definite=False)
    # eigh rather than Cholesky so a singular (semi-definite) process covariance is accepted.
    vals, vecs = np.linalg.eigh(0.5 * (S + S.T))
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


@dataclass(frozen=True)
class LinearGaussianModel:
    """The plant (2.1) with an optional known input G u[k]; validated once, immutable.

    Shapes: A (N, N), B (N, M), C (P, N), D (P, L), G (N, U) or None. Scalars and 1-D
    inputs are accepted where the paper uses scalars (C may be given as a row of length N).
    DD' must be positive definite because the filters invert it (Theorem 1).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    G: Optional[np.ndarray] = None
    BBt: np.ndarray = field(init=False, repr=False, compare=False)
    DDt: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        A = as_matrix('A', self.A)
        if A.shape[0] != A.shape[1]:
            raise ModelError(f'A must be square (N x N), got shape {A.shape}')
        n = A.shape[0]
        B = as_matrix('B', self.B, rows=n)
        C = as_matrix('C', self.C, cols=n, vector_as='row' if n > 1 else 'column')
        D = as_matrix('D', self.D, rows=C.shape[0])
        G = None if self.G is None else as_matrix('G', self.G, rows=n)
        BBt = B @ B.T
        DDt = D @ D.T
        check_symmetric('DD\' (measurement covariance)', DDt, definite=True)
        for name, value in (('A', A), ('B', B), ('C', C), ('D', D), ('G', G), ('BBt', BBt),
                            ('DDt', DDt)):
            if value is not None:
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_covariances(cls, A, process_cov, C, measurement_cov, G=None):
        """Build a model from the covariances BB' and DD' instead of the noise matrices."""
        return cls(A=A, B=covariance_factor('process_cov', process_cov), C=C,
                   D=covariance_factor('measurement_cov', measurement_cov), G=G)

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    @property
    def n_inputs(self) -> int:
        return 0 if self.G is None else self.G.shape[1]

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    def input_term(self, u) -> Optional[np.ndarray]:
        """G u as an N-vector, or None when the model has no input or u is None."""
        if u is None or self.G is None:
            return None
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape[0] != self.G.shape[1]:
            raise ModelError(f'u has length {u.shape[0]}, G expects {self.G.shape[1]}')
        return self.G @ u

    def replace(self, **changes) -> 'LinearGaussianModel':
        """A new validated model with some matrices changed (e.g. an estimated A)."""
        return replace(self, **changes)

    def __eq__(self, other):
        if not isinstance(other, LinearGaussianModel):
            return NotImplemented
        pairs = ((self.A, other.A), (self.B, other.B), (self.C, other.C), (self.D, other.D))
        if (self.G is None) != (other.G is None):
            return False
        same = all(a.shape == b.shape and np.array_equal(a, b) for a, b in pairs)
        return same and (self.G is None or np.array_equal(self.G, other.G))

    __hash__ = None


@dataclass(frozen=True)
class ModelSet:
    """The set of possible dynamics 𝒜 with prior probabilities P_𝒜 (Section 2.1.1)."""

    models: Sequence[LinearGaussianModel]
    probabilities: Optional[Sequence[float]] = None
    names: Optional[Sequence[str]] = None

    def __post_init__(self):
        models = tuple(self.models)
        if not models:
            raise ModelError('a ModelSet needs at least one model')
        for i, m in enumerate(models):
            if not isinstance(m, LinearGaussianModel):
                raise ModelError(f'models[{i}] is {type(m).__name__}, not a LinearGaussianModel')
            if (m.n_states, m.n_outputs) != (models[0].n_states, models[0].n_outputs):
                raise ModelError(
                    f'models[{i}] has N={m.n_states}, P={m.n_outputs}; models[0] has '
                    f'N={models[0].n_states}, P={models[0].n_outputs}')
        if self.probabilities is None:
            p = np.full(len(models), 1.0 / len(models))
        else:
            p = np.asarray(self.probabilities, dtype=float).reshape(-1)
            if p.shape[0] != len(models):
                raise ModelError(
                    f'probabilities has {p.shape[0]} entries for {len(models)} models')
            if np.any(~np.isfinite(p)) or np.any(p < 0) or p.sum() <= 0:
                raise ModelError(f'probabilities must be non-negative, got {p.tolist()}')
            if abs(p.sum() - 1.0) > 1e-9:
                raise ModelError(f'probabilities must sum to 1, got sum {p.sum():.12g}')
        p.setflags(write=False)
        names = tuple(self.names) if self.names is not None else tuple(
            f'model{i}' for i in range(len(models)))
        if len(names) != len(models):
            raise ModelError(f'names has {len(names)} entries for {len(models)} models')
        object.__setattr__(self, 'models', models)
        object.__setattr__(self, 'probabilities', p)
        object.__setattr__(self, 'names', names)

    def __len__(self):
        return len(self.models)

    def __iter__(self):
        return iter(zip(self.names, self.models, self.probabilities))

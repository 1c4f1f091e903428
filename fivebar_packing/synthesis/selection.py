"""GRA-C: grey relational analysis with CRITIC weights, for picking one Pareto solution (Section 2.4).

Steps (Eqs. 25-33): normalise the objectives (smaller is better) and the decision variables
(min-max); weight the objectives by CRITIC (contrast S_i times conflict R_i); take the grey
relational grade r_ih of each variable h against each objective i (rho = 0.5); the G-C index of
solution j is sum_i w_i sum_h sigma_ih x'_h(j) with sigma_ih = r_ih / sum_h r_ih. Larger is better.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# How the synthesis picks among the stage-2 candidates that meet every requirement: the first in
# G-C order (the paper's GRA-C), or the one with the shortest time-optimal double cycle.
SELECTIONS = ('gra-c', 'fastest')


@dataclass(frozen=True)
class GraCResult:
    """Weights, grades and the G-C index of each solution."""

    weights: np.ndarray  # (p,) CRITIC weights of the objectives
    contrast: np.ndarray  # (p,) S_i, the "index variability"
    conflict: np.ndarray  # (p,) R_i, the "indicator conflict"
    grades: np.ndarray  # (p, m) grey relational grade r_ih
    gc_index: np.ndarray  # (q,) G-C index E_j
    ranking: np.ndarray  # (q,) solution indices, best first

    @property
    def best(self) -> int:
        return int(self.ranking[0])


def _minmax(a: np.ndarray, larger_is_better: bool) -> np.ndarray:
    """Column-wise min-max scaling to [0, 1]; a constant column scales to 0."""
    lo = a.min(axis=0)
    span = a.max(axis=0) - lo
    safe = np.where(span > 0, span, 1.0)
    z = (a - lo) / safe if larger_is_better else (a.max(axis=0) - a) / safe
    return np.where(span > 0, z, 0.0)


def critic_weights(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CRITIC weights (Eqs. 25-29) of objectives F (q, p), all minimised.

    Returns (weights, contrast S, conflict R, normalised objectives F').
    """
    Fn = _minmax(F, larger_is_better=False)
    q, p = Fn.shape
    S = Fn.std(axis=0, ddof=1) if q > 1 else np.zeros(p)
    with np.errstate(invalid='ignore', divide='ignore'):
        # one solution: no correlation (np.cov would warn about its degrees of freedom on stderr)
        r = np.corrcoef(Fn, rowvar=False) if p > 1 and q > 1 else np.zeros((p, p))
    r = np.atleast_2d(np.nan_to_num(r, nan=0.0))
    np.fill_diagonal(r, 1.0)
    R = (1.0 - r).sum(axis=1)
    G = S * R
    w = G / G.sum() if G.sum() > 0 else np.full(p, 1.0 / p)
    return w, S, R, Fn


def gra_c(X: np.ndarray, F: np.ndarray, rho: float = 0.5) -> GraCResult:
    """Rank Pareto solutions: X (q, m) decision variables, F (q, p) minimised objectives."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    F = np.atleast_2d(np.asarray(F, dtype=float))
    if X.shape[0] != F.shape[0]:
        raise ValueError(f'{X.shape[0]} solutions in X but {F.shape[0]} in F')
    if X.shape[0] == 0:
        raise ValueError('GRA-C needs at least one solution')
    if not (np.isfinite(X).all() and np.isfinite(F).all()):
        raise ValueError('GRA-C needs finite X and F')
    if not 0 < rho <= 1:
        raise ValueError(f'rho must lie in (0, 1], got {rho}')
    w, S, R, Fn = critic_weights(F)
    # The decision variables are normalised like the objectives (Eq. 25, smaller is better): the
    # paper's picks sit at the small-link end of the variables (Table 8: L3, L6 smallest of the four).
    Xn = _minmax(X, larger_is_better=False)
    # delta[i, h, j] = |f'_i(j) - x'_h(j)|
    delta = np.abs(Fn.T[:, None, :] - Xn.T[None, :, :])
    dmin = delta.min(axis=(1, 2), keepdims=True)
    dmax = delta.max(axis=(1, 2), keepdims=True)
    with np.errstate(invalid='ignore', divide='ignore'):
        zeta = (dmin + rho * dmax) / (delta + rho * dmax)
    zeta = np.where(dmax > 0, zeta, 1.0)
    grades = zeta.mean(axis=2)  # (p, m), Eq. 31
    sigma = grades / grades.sum(axis=1, keepdims=True)  # Eq. 32
    E = (w[:, None] * sigma) @ Xn.T  # (p, q)
    gc = E.sum(axis=0)  # Eq. 33
    ranking = np.argsort(-gc, kind='stable')
    return GraCResult(weights=w, contrast=S, conflict=R, grades=grades, gc_index=gc, ranking=ranking)

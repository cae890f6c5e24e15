"""Seeded, deterministic samplers over the unit cube, all with one ask/tell interface.

``ask(n)`` returns an (n, D) array of points in [0, 1]^D; ``tell(points, values)`` hands back the
values to *minimise* for the points of the last ask (``inf`` for a point without a valid
episode). The same seed and the same told values always give the same points, which is what
lets a campaign resume by replaying its stored evaluations instead of simulating them again.

- ``uniform``: independent uniform points; the only sampler whose hit rate estimates the failure
  probability under the nominal spawn-time distribution.
- ``sobol``, ``halton``: scrambled low-discrepancy sequences (``scipy.stats.qmc``); their rate is
  an estimate of the same probability, with lower variance on smooth indicators.
- ``cross-entropy``: a Gaussian with full covariance, refitted each generation to the elite
  fraction, with smoothing (Rubinstein & Kroese 2004). A full covariance can learn the *relative*
  timing of two agents, which per-dimension histograms cannot (FIELD_NOTES.md).
- ``cmaes``: (mu/mu_w, lambda)-CMA-ES with cumulative step-size adaptation and rank-one and
  rank-mu covariance updates, with the default strategy parameters of Hansen (2016), "The CMA
  Evolution Strategy: A Tutorial", Table 1. Samples outside the cube are evaluated at their
  projection onto it, and the ranking adds the squared distance to the cube as a penalty.

The first generation of the two adaptive samplers is uniform, so every campaign starts from the
nominal distribution.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.stats import qmc

SAMPLERS = ("uniform", "sobol", "halton", "cross-entropy", "cmaes")


def _ranked_values(values: np.ndarray) -> np.ndarray:
    """Values with every non-finite entry replaced by one worse than the worst finite one."""
    v = np.asarray(values, dtype=np.float64).copy()
    bad = ~np.isfinite(v)
    if bad.any():
        worst = v[~bad].max() if (~bad).any() else 0.0
        v[bad] = worst + 1.0 + abs(worst)
    return v


class Sampler:
    """Base class: keeps the dimension and the seeded generator."""

    name = ""
    estimates_nominal = False
    """Its hit rate estimates the failure probability under the nominal distribution."""

    def __init__(self, dim: int, seed: int):
        if dim < 1:
            raise ValueError(f"a sampler needs dim >= 1, got {dim}")
        self.dim = dim
        self.rng = np.random.default_rng(seed)

    def ask(self, n: int) -> np.ndarray:
        raise NotImplementedError

    def tell(self, points: np.ndarray, values: np.ndarray) -> None:
        """Non-adaptive samplers ignore what they are told."""


class UniformSampler(Sampler):
    name = "uniform"
    estimates_nominal = True

    def ask(self, n: int) -> np.ndarray:
        return self.rng.random((n, self.dim))


class QMCSampler(Sampler):
    """Scrambled Sobol' or Halton points, in sequence order across asks."""

    estimates_nominal = True

    def __init__(self, dim: int, seed: int, kind: str = "sobol"):
        super().__init__(dim, seed)
        self.name = kind
        if kind == "sobol":
            self.engine = qmc.Sobol(dim, scramble=True, seed=self.rng)
        elif kind == "halton":
            self.engine = qmc.Halton(dim, scramble=True, seed=self.rng)
        else:
            raise ValueError(f"unknown QMC kind {kind!r}")

    def ask(self, n: int) -> np.ndarray:
        with warnings.catch_warnings():
            # Sobol' balance holds for powers of 2; a campaign's last, shorter batch breaks it only there.
            warnings.filterwarnings("ignore", message=".*balance properties.*")
            return self.engine.random(n)


class CrossEntropySampler(Sampler):
    """Full-covariance Gaussian cross-entropy search.

    Args:
        elite_frac: share of each generation the next Gaussian is fitted to.
        smoothing: weight of the new fit against the old one (1 = no memory).
        min_var: variance floor added to the diagonal, so the search never collapses.
    """

    name = "cross-entropy"

    def __init__(self, dim: int, seed: int, elite_frac: float = 0.1, smoothing: float = 0.7, min_var: float = 1e-4):
        super().__init__(dim, seed)
        if not 0.0 < elite_frac <= 1.0 or not 0.0 < smoothing <= 1.0:
            raise ValueError("elite_frac and smoothing must be in (0, 1]")
        self.elite_frac, self.smoothing, self.min_var = elite_frac, smoothing, min_var
        self.mean: np.ndarray | None = None  # None: still uniform
        self.cov = np.eye(dim) / 12.0

    def ask(self, n: int) -> np.ndarray:
        if self.mean is None:
            return self.rng.random((n, self.dim))
        x = self.rng.multivariate_normal(self.mean, self.cov, size=n, method="cholesky")
        return np.clip(x, 0.0, 1.0)

    def tell(self, points: np.ndarray, values: np.ndarray) -> None:
        v = _ranked_values(values)
        n_elite = max(2, int(math.ceil(self.elite_frac * len(v))))
        elite = np.asarray(points)[np.argsort(v, kind="stable")[:n_elite]]
        mean = elite.mean(0)
        cov = np.cov(elite, rowvar=False).reshape(self.dim, self.dim) + self.min_var * np.eye(self.dim)
        if self.mean is None:
            self.mean, self.cov = mean, cov
            return
        a = self.smoothing
        self.mean = a * mean + (1.0 - a) * self.mean
        self.cov = a * cov + (1.0 - a) * self.cov


class CMAESSampler(Sampler):
    """CMA-ES in the unit cube (Hansen 2016, Table 1 defaults for the population of each ask).

    Args:
        sigma0: initial step size in cube units.
    """

    name = "cmaes"

    def __init__(self, dim: int, seed: int, sigma0: float = 0.25):
        super().__init__(dim, seed)
        self.sigma = sigma0
        self.mean: np.ndarray | None = None
        self.c = np.eye(dim)
        self.p_sigma = np.zeros(dim)
        self.p_c = np.zeros(dim)
        self.generation = 0
        self._raw: np.ndarray | None = None
        self.chi_n = math.sqrt(dim) * (1.0 - 1.0 / (4.0 * dim) + 1.0 / (21.0 * dim * dim))

    def ask(self, n: int) -> np.ndarray:
        if self.mean is None:
            self._raw = self.rng.random((n, self.dim))
            return self._raw.copy()
        vals, vecs = np.linalg.eigh(self.c)
        scale = vecs * np.sqrt(np.maximum(vals, 1e-20))
        z = self.rng.standard_normal((n, self.dim))
        self._raw = self.mean + self.sigma * z @ scale.T
        return np.clip(self._raw, 0.0, 1.0)

    def tell(self, points: np.ndarray, values: np.ndarray) -> None:
        raw = self._raw
        if raw is None or len(raw) != len(values):
            raise ValueError("tell must follow the ask that made the points")
        v = _ranked_values(values) + ((raw - np.clip(raw, 0.0, 1.0)) ** 2).sum(-1)
        order = np.argsort(v, kind="stable")
        lam = len(v)
        if self.mean is None:  # the uniform first generation only places the mean
            self.mean = raw[order[: max(1, lam // 2)]].mean(0)
            return
        if lam < 4:  # too few to adapt (a campaign's last, short batch)
            return
        n = self.dim
        mu = lam // 2
        w = math.log((lam + 1) / 2) - np.log(np.arange(1, mu + 1))
        w /= w.sum()
        mu_eff = 1.0 / (w**2).sum()
        c_sigma = (mu_eff + 2) / (n + mu_eff + 5)
        d_sigma = 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_sigma
        c_c = (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)
        c_1 = 2 / ((n + 1.3) ** 2 + mu_eff)
        c_mu = min(1 - c_1, 2 * (mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + mu_eff))
        y = (raw[order[:mu]] - self.mean) / self.sigma  # (mu, n)
        y_w = w @ y
        self.mean = self.mean + self.sigma * y_w
        vals, vecs = np.linalg.eigh(self.c)
        c_inv_sqrt = vecs @ np.diag(1.0 / np.sqrt(np.maximum(vals, 1e-20))) @ vecs.T
        self.p_sigma = (1 - c_sigma) * self.p_sigma + math.sqrt(c_sigma * (2 - c_sigma) * mu_eff) * (c_inv_sqrt @ y_w)
        self.generation += 1
        norm_ps = np.linalg.norm(self.p_sigma)
        h_sigma = norm_ps / math.sqrt(1 - (1 - c_sigma) ** (2 * self.generation)) < (1.4 + 2 / (n + 1)) * self.chi_n
        self.p_c = (1 - c_c) * self.p_c + h_sigma * math.sqrt(c_c * (2 - c_c) * mu_eff) * y_w
        delta_h = (1 - h_sigma) * c_c * (2 - c_c)
        rank_mu = (w[:, None] * y).T @ y
        self.c = (1 - c_1 - c_mu) * self.c + c_1 * (np.outer(self.p_c, self.p_c) + delta_h * self.c) + c_mu * rank_mu
        self.c = 0.5 * (self.c + self.c.T)
        self.sigma *= math.exp((c_sigma / d_sigma) * (norm_ps / self.chi_n - 1))
        self.sigma = min(self.sigma, 1.0)


def make_sampler(name: str, dim: int, seed: int) -> Sampler:
    """The sampler of that name (one of ``SAMPLERS``)."""
    if name == "uniform":
        return UniformSampler(dim, seed)
    if name in ("sobol", "halton"):
        return QMCSampler(dim, seed, name)
    if name == "cross-entropy":
        return CrossEntropySampler(dim, seed)
    if name == "cmaes":
        return CMAESSampler(dim, seed)
    raise ValueError(f"unknown sampler {name!r} (known: {', '.join(SAMPLERS)})")

"""The cross-entropy method (CEM / iCEM) over action sequences, model-agnostic.

The optimizer knows nothing of models, images or units: it minimises a cost callable
over sequences ``(N, T, D)`` (N samples, T planned actions, D action dimensions) inside
box bounds. The tactile MPC controller (:mod:`tactile_studio.control.mpc`) wraps it with
the predictor, the action normalisation and the receding horizon.

Defaults follow the paper and the authors' released code: 3 iterations of 100 samples,
10 elites, a full-covariance Gaussian over the whole ``T * D`` vector with mean 0 and std 1
(in the caller's normalised units), samples beyond 1.5 std re-drawn, no warm start.
The options add what later work found useful (iCEM, Pinneri et al. 2020): time-correlated
("coloured") noise, a smoothed update, and a warm start from the shifted previous plan
(see :func:`shift_plan`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tactile_studio.errors import ConfigError

CostFn = Callable[[np.ndarray], np.ndarray]  # (N, T, D) float -> (N,) float, lower is better


class PlanningStopped(Exception):
    """Raised by a cost callable (or checked by ``stop``) to end an optimisation early.

    :meth:`CEM.optimize` then returns what its finished iterations found; raised during the
    first iteration, it propagates (there is nothing to return).
    """


@dataclass(frozen=True)
class CEMConfig:
    """CEM settings; the defaults are the paper's."""

    iterations: int = 3  # paper: 3
    samples: int = 100  # paper text: 100 per iteration (the authors' configs: 400 ball, 200 stick/die)
    elites: int = 10  # authors' code: 10
    covariance: str = "full"  # "full": one Gaussian over the whole (T*D) vector, as the authors; or "diagonal"
    init_std: float = 1.0  # in the caller's (normalised) units, as the authors
    truncate_std: float | None = 1.5  # samples beyond this many std are re-drawn (or clipped); None: off
    truncation: str = "redraw"  # "redraw" (authors) or "clip"
    noise_beta: float = 0.0  # 0: white noise; iCEM's coloured noise uses ~2-2.5 (power-law PSD 1/f^beta over time)
    smoothing: float = 0.0  # new = smoothing * old + (1 - smoothing) * elites' statistic (iCEM: 0.1); 0 = authors
    cov_reg: float = 1e-4  # added to the covariance diagonal: 10 elites in 15 dims give a singular estimate
    min_std: float = 1e-3  # floor of the per-dimension std so the search never collapses to a point
    max_redraws: int = 20  # re-draw rounds before any leftover out-of-range component is clipped

    def __post_init__(self) -> None:
        for name in ("iterations", "samples", "elites", "max_redraws"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "max_redraws" else 1):
                raise ConfigError(f"CEMConfig.{name} must be a positive integer, got {v!r}")
        if self.elites > self.samples:
            raise ConfigError(f"CEMConfig.elites ({self.elites}) cannot exceed CEMConfig.samples ({self.samples})")
        if self.covariance not in ("full", "diagonal"):
            raise ConfigError(f"CEMConfig.covariance must be 'full' or 'diagonal', got {self.covariance!r}")
        if self.truncation not in ("redraw", "clip"):
            raise ConfigError(f"CEMConfig.truncation must be 'redraw' or 'clip', got {self.truncation!r}")
        t = self.truncate_std
        if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
            raise ConfigError(f"CEMConfig.truncate_std must be a positive number or None, got {t!r}")
        for name in ("init_std", "cov_reg", "min_std", "noise_beta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"CEMConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.init_std <= 0:
            raise ConfigError(f"CEMConfig.init_std must be positive, got {self.init_std!r}")
        if not 0 <= self.smoothing < 1:
            raise ConfigError(f"CEMConfig.smoothing must be in [0, 1), got {self.smoothing!r}")


@dataclass
class CEMResult:
    """What one optimisation returns.

    Attributes:
        best: (T, D) the lowest-cost sequence evaluated in any iteration.
        best_cost: its cost.
        mean: (T, D) the elites' mean after the last iteration (the next warm start's source).
        std: (T, D) the per-dimension std of the final distribution.
        iteration_costs: the best cost of each iteration (diagnostics, film-strip captions).
        evaluations: how many sequences the cost callable scored.
        top: (E, T, D) the ``elites`` lowest-cost sequences of all iterations, best first
            (``top[0]`` is ``best``); what a local refinement starts from.
        top_costs: (E,) their costs.
    """

    best: np.ndarray
    best_cost: float
    mean: np.ndarray
    std: np.ndarray
    top: np.ndarray
    top_costs: np.ndarray
    iteration_costs: list[float] = field(default_factory=list)
    evaluations: int = 0


def powerlaw_noise(rng: np.random.Generator, beta: float, shape: tuple[int, ...]) -> np.ndarray:
    """Gaussian noise with power spectrum ~ 1/f^beta along the last axis, unit marginal variance.

    Timmer & Koenig's method as in the ``colorednoise`` package that iCEM uses; beta = 0 is
    white noise, larger beta gives smoother sequences over time.

    Args:
        rng: the generator.
        beta: the spectral exponent.
        shape: (..., T); T is the time axis.
    """
    n = shape[-1]
    if beta == 0 or n < 2:
        return rng.standard_normal(shape)
    f = np.fft.rfftfreq(n)
    f[f < 1.0 / n] = 1.0 / n
    scale = f ** (-beta / 2.0)  # (n//2 + 1,)
    w = scale[1:].copy()
    w[-1] *= (1 + (n % 2)) / 2.0
    sigma = 2.0 * np.sqrt(np.sum(w**2)) / n
    sr = rng.standard_normal((*shape[:-1], f.size)) * scale
    si = rng.standard_normal((*shape[:-1], f.size)) * scale
    if n % 2 == 0:
        si[..., -1] = 0.0
        sr[..., -1] *= math.sqrt(2.0)
    si[..., 0] = 0.0
    sr[..., 0] *= math.sqrt(2.0)
    return np.fft.irfft(sr + 1j * si, n=n, axis=-1) / sigma


def shift_plan(plan: np.ndarray, shift: int, *, fill: str = "last") -> np.ndarray:
    """The previous plan moved ``shift`` steps earlier, for a warm start (iCEM).

    Args:
        plan: (T, D) a mean or best sequence.
        shift: how many leading steps were executed since it was planned (>= 0).
        fill: what enters at the end: ``"last"`` repeats the final action, ``"zero"`` adds zeros.

    Returns:
        (T, D) the shifted plan.
    """
    plan = np.asarray(plan, dtype=float)
    if shift <= 0:
        return plan.copy()
    t = plan.shape[0]
    tail = plan[-1:] if fill == "last" else np.zeros_like(plan[-1:])
    kept = plan[min(shift, t):]
    return np.concatenate([kept, np.repeat(tail, t - kept.shape[0], axis=0)], axis=0)


def _bounds(value, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), shape).astype(float)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"CEM {name} bounds must be finite")
    return arr


class CEM:
    """The cross-entropy method over (T, D) action sequences.

    Args:
        config: the settings (never mutated).
        rng: a seeded generator; one optimizer's results are reproducible from it.

    Example::

        planner = CEM(CEMConfig(), np.random.default_rng(0))
        result = planner.optimize(cost, horizon=5, dim=3, lower=-2.0, upper=2.0)
        first_action = result.best[0]
    """

    def __init__(self, config: CEMConfig | None = None, rng: np.random.Generator | None = None):
        self.config = config or CEMConfig()
        if rng is None:
            raise ConfigError("CEM needs an explicit numpy Generator (np.random.default_rng(seed))")
        self.rng = rng

    def _standard_noise(self, n: int, horizon: int, dim: int) -> np.ndarray:
        """(n, T*D) standard-normal noise, coloured over time, truncated as configured."""
        cfg = self.config
        z = powerlaw_noise(self.rng, cfg.noise_beta, (n, dim, horizon)).transpose(0, 2, 1)  # (n, T, D)
        t = cfg.truncate_std
        if t is not None:
            # Re-drawing single components would break the time correlation of coloured noise.
            if cfg.truncation == "redraw" and cfg.noise_beta == 0:
                for _ in range(cfg.max_redraws):
                    bad = np.abs(z) > t
                    if not bad.any():
                        break
                    z[bad] = self.rng.standard_normal(int(bad.sum()))
            z = np.clip(z, -t, t)
        return z.reshape(n, horizon * dim)

    def optimize(self, cost_fn: CostFn, *, horizon: int, dim: int, lower, upper,
                 init_mean: np.ndarray | None = None, init_std: float | np.ndarray | None = None,
                 stop: Callable[[], bool] | None = None) -> CEMResult:
        """Minimise ``cost_fn`` over sequences of ``horizon`` actions of ``dim`` components.

        Args:
            cost_fn: ``(N, T, D) -> (N,)``; non-finite costs count as +inf.
            horizon: T.
            dim: D.
            lower, upper: bounds, scalars or arrays broadcastable to (T, D); samples are clipped into them.
            init_mean: (T, D) the initial mean (default zeros; a warm start passes :func:`shift_plan`).
            init_std: scalar or (T, D) initial std (default ``config.init_std``).
            stop: checked before every iteration after the first; True ends the optimisation
                there. A cost callable that raises :class:`PlanningStopped` ends it at once
                (the unfinished iteration is dropped). ``len(result.iteration_costs)`` says
                how many iterations finished.

        Returns:
            A :class:`CEMResult`.

        Raises:
            PlanningStopped: raised by the cost callable during the first iteration.
        """
        cfg = self.config
        shape = (horizon, dim)
        lo, hi = _bounds(lower, shape, "lower"), _bounds(upper, shape, "upper")
        if np.any(lo > hi):
            raise ConfigError("CEM lower bounds exceed upper bounds")
        mean = np.zeros(shape) if init_mean is None else np.array(init_mean, dtype=float).reshape(shape)
        mean = np.clip(mean, lo, hi).reshape(-1)  # (T*D,)
        std0 = np.broadcast_to(np.asarray(cfg.init_std if init_std is None else init_std, dtype=float), shape)
        k = horizon * dim
        if cfg.covariance == "full":
            cov = np.diag(std0.reshape(-1) ** 2)  # (T*D, T*D)
        std = std0.reshape(-1).copy()  # (T*D,)
        best, best_cost, history, evals = mean.reshape(shape).copy(), math.inf, [], 0
        top, top_costs = np.empty((0, *shape)), np.empty(0)
        for it in range(cfg.iterations):
            if it > 0 and stop is not None and stop():
                break
            z = self._standard_noise(cfg.samples, horizon, dim)  # (N, T*D)
            if cfg.covariance == "full":
                chol = _cholesky(cov)
                x = mean + z @ chol.T
            else:
                x = mean + z * std
            x = np.clip(x.reshape(cfg.samples, *shape), lo, hi)  # (N, T, D)
            try:
                costs = np.asarray(cost_fn(x), dtype=float).reshape(-1)
            except PlanningStopped:
                if it == 0:
                    raise
                break
            if costs.shape[0] != cfg.samples:
                raise ConfigError(f"the cost callable returned {costs.shape[0]} costs for {cfg.samples} samples")
            costs = np.where(np.isfinite(costs), costs, math.inf)
            evals += cfg.samples
            order = np.argsort(costs, kind="stable")
            if costs[order[0]] < best_cost:
                best_cost, best = float(costs[order[0]]), x[order[0]].copy()
            history.append(float(costs[order[0]]))
            top = np.concatenate([top, x[order[: cfg.elites]]])
            top_costs = np.concatenate([top_costs, costs[order[: cfg.elites]]])
            keep = np.argsort(top_costs, kind="stable")[: cfg.elites]
            top, top_costs = top[keep], top_costs[keep]
            elites = x[order[: cfg.elites]].reshape(cfg.elites, k)  # (E, T*D)
            a = cfg.smoothing
            mean = a * mean + (1 - a) * elites.mean(axis=0)
            if cfg.covariance == "full":
                centred = elites - elites.mean(axis=0)
                new_cov = centred.T @ centred / max(cfg.elites - 1, 1)
                cov = a * cov + (1 - a) * new_cov + cfg.cov_reg * np.eye(k)
                cov[np.diag_indices(k)] = np.maximum(np.diag(cov), cfg.min_std**2)
                std = np.sqrt(np.diag(cov))
            else:
                std = np.maximum(a * std + (1 - a) * elites.std(axis=0, ddof=1 if cfg.elites > 1 else 0), cfg.min_std)
        return CEMResult(best=best, best_cost=best_cost, mean=mean.reshape(shape), std=std.reshape(shape),
                         top=top, top_costs=top_costs, iteration_costs=history, evaluations=evals)


def _cholesky(cov: np.ndarray) -> np.ndarray:
    """A lower factor L with L L^T = cov, robust to a nearly singular estimate."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh((cov + cov.T) / 2)
        return vecs * np.sqrt(np.clip(vals, 0.0, None))

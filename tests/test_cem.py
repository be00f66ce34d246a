"""The CEM planner on known costs: it finds the minimum, respects bounds, is seeded."""

import numpy as np
import pytest

from tactile_studio.control.cem import CEM, CEMConfig, powerlaw_noise, shift_plan
from tactile_studio.errors import ConfigError

T, D = 15, 3
TARGET = np.linspace(-0.8, 0.8, T * D).reshape(T, D)


def quadratic(x):  # (N, T, D) -> (N,)
    return ((x - TARGET) ** 2).sum(axis=(1, 2))


@pytest.mark.parametrize("covariance,horizon,truncate", [("diagonal", 15, 1.5), ("full", 5, None)])
def test_finds_the_minimum_of_a_shifted_quadratic(covariance, horizon, truncate):
    # 15 x 3 = 45 dims: a full covariance from 40 elites is rank-deficient and crawls there
    # (docs/control.md), so it is tested at the planner's real size, 5 planned actions x 3.
    target = TARGET[:horizon]

    def cost(x):
        return ((x - target) ** 2).sum(axis=(1, 2))

    cfg = CEMConfig(iterations=10, samples=400, elites=40, covariance=covariance, truncate_std=truncate)
    result = CEM(cfg, np.random.default_rng(0)).optimize(cost, horizon=horizon, dim=D, lower=-2.0, upper=2.0)
    assert result.best.shape == (horizon, D) and result.mean.shape == (horizon, D)
    assert np.abs(result.mean - target).max() < 0.2
    assert result.best_cost == pytest.approx(cost(result.best[None])[0])
    assert result.best_cost < 0.15 < cost(np.zeros((1, horizon, D)))[0]
    assert result.iteration_costs[-1] <= result.iteration_costs[0]
    assert result.evaluations == 10 * 400


def test_paper_defaults_improve_over_the_initial_mean():
    cfg = CEMConfig()
    assert (cfg.iterations, cfg.samples, cfg.elites, cfg.covariance, cfg.truncate_std) == (3, 100, 10, "full", 1.5)
    result = CEM(cfg, np.random.default_rng(1)).optimize(quadratic, horizon=T, dim=D, lower=-2, upper=2)
    assert result.best_cost < quadratic(np.zeros((1, T, D)))[0]


def test_bounds_are_respected_and_the_optimum_sits_on_them():
    seen = []

    def cost(x):
        seen.append(x.copy())
        return ((x - 5.0) ** 2).sum(axis=(1, 2))  # the minimum lies outside the box

    lower, upper = np.array([-1.0, -0.5, -0.2]), np.array([1.0, 0.5, 0.2])
    cfg = CEMConfig(iterations=10, samples=400, elites=40, covariance="diagonal")
    result = CEM(cfg, np.random.default_rng(2)).optimize(cost, horizon=5, dim=3, lower=lower, upper=upper)
    allx = np.concatenate(seen)
    assert np.all(allx >= lower - 1e-12) and np.all(allx <= upper + 1e-12)
    np.testing.assert_allclose(result.mean, np.broadcast_to(upper, (5, 3)), atol=0.1)


def test_truncation_redraws_beyond_1_5_std():
    seen = []
    CEM(CEMConfig(iterations=1, samples=500, elites=10), np.random.default_rng(3)).optimize(
        lambda x: seen.append(x) or np.zeros(len(x)), horizon=4, dim=3, lower=-10, upper=10)
    x = seen[0]
    assert np.abs(x).max() <= 1.5 + 1e-9
    assert np.abs(x).max() > 1.3  # not clipped to a lump at the edge: re-drawn
    assert np.mean(np.isclose(np.abs(x), 1.5)) < 0.01


def test_seeded_results_repeat():
    cfg = CEMConfig()
    a = CEM(cfg, np.random.default_rng(7)).optimize(quadratic, horizon=T, dim=D, lower=-2, upper=2)
    b = CEM(cfg, np.random.default_rng(7)).optimize(quadratic, horizon=T, dim=D, lower=-2, upper=2)
    np.testing.assert_array_equal(a.best, b.best)
    with pytest.raises(ConfigError, match="Generator"):
        CEM(cfg, None)


def test_coloured_noise_is_smoother_and_unit_variance():
    rng = np.random.default_rng(0)
    white, red = powerlaw_noise(rng, 0.0, (4000, 16)), powerlaw_noise(rng, 2.0, (4000, 16))
    assert red.std() == pytest.approx(1.0, rel=0.25)
    assert np.abs(np.diff(red, axis=1)).mean() < 0.6 * np.abs(np.diff(white, axis=1)).mean()
    cfg = CEMConfig(noise_beta=2.0, iterations=6, samples=200, elites=20, covariance="diagonal")
    result = CEM(cfg, np.random.default_rng(0)).optimize(quadratic, horizon=T, dim=D, lower=-2, upper=2)
    assert result.best_cost < 0.5 * quadratic(np.zeros((1, T, D)))[0]


def test_warm_start_shift_and_nonfinite_costs():
    plan = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(shift_plan(plan, 1), [[3, 4, 5], [6, 7, 8], [9, 10, 11], [9, 10, 11]])
    np.testing.assert_array_equal(shift_plan(plan, 2, fill="zero")[-1], [0, 0, 0])

    def cost(x):
        c = quadratic(np.repeat(x, 3, axis=1))
        c[::2] = np.nan  # a model that blew up on some samples
        return c

    result = CEM(CEMConfig(), np.random.default_rng(0)).optimize(cost, horizon=5, dim=3, lower=-2, upper=2,
                                                                init_mean=TARGET[::3])
    assert np.isfinite(result.best_cost)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="elites"):
        CEMConfig(samples=5, elites=10)
    with pytest.raises(ConfigError, match="covariance"):
        CEMConfig(covariance="banded")

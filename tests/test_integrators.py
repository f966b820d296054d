import math

import numpy as np
import pytest

from mpcbench.solvers.integrators import Plant, discretize
from mpcbench.solvers.models import UNICYCLE

X0 = np.array([0.1, -0.2, 0.3])
U = np.array([1.2, 0.7])
T = 2.0


def _error(method: str, steps: int) -> float:
    dt = T / steps
    F = discretize(UNICYCLE, method, dt)
    x = X0.copy()
    for _ in range(steps):
        x = np.asarray(F(x, U)).ravel()
    return float(np.linalg.norm(x - UNICYCLE.exact_flow(X0, U, T)))


@pytest.mark.parametrize(("method", "order"), [("euler", 1), ("rk4", 4)])
def test_global_error_order(method, order):
    errors = [_error(method, n) for n in (20, 40, 80)]
    slopes = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(abs(s - order) < 0.15 for s in slopes), slopes


def test_rk4_is_far_more_accurate_than_euler():
    assert _error("rk4", 10) < 1e-4 * _error("euler", 10)


def test_exact_flow_straight_line_limit():
    x = UNICYCLE.exact_flow(np.array([1.0, 2.0, math.pi / 3]), np.array([0.5, 0.0]), 2.0)
    np.testing.assert_allclose(x, [1.0 + math.cos(math.pi / 3), 2.0 + math.sin(math.pi / 3), math.pi / 3])
    tiny = UNICYCLE.exact_flow(np.zeros(3), np.array([1.0, 1e-12]), 1.0)
    np.testing.assert_allclose(tiny, [1.0, 0.0, 1e-12], atol=1e-12)


def test_exact_flow_is_a_circular_arc():
    # v = 1, omega = pi/2 for 1 s: a quarter circle of radius 2/pi.
    x = UNICYCLE.exact_flow(np.zeros(3), np.array([1.0, math.pi / 2]), 1.0)
    r = 2 / math.pi
    np.testing.assert_allclose(x, [r, r, math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("method", ["exact", "euler", "rk4"])
def test_plant_path_ends_at_step(method):
    plant = Plant(UNICYCLE, method, 0.2)
    path = plant.paths(X0[None], U[None], 8)[0]
    assert path.shape == (9, 3)
    np.testing.assert_allclose(path[0], X0)
    np.testing.assert_allclose(path[-1], plant.step(X0, U))


def test_plant_rejects_unknown_method():
    with pytest.raises(ValueError, match="plant = 'midpoint'"):
        Plant(UNICYCLE, "midpoint", 0.2)

import math

import pytest

from mpcbench.solvers.problem import Obstacle, OcpProblem, ProblemError


def test_defaults_are_valid_and_normalized():
    p = OcpProblem(Q=[1, 5, 0.1], goal=[1, 2, 0])
    assert p.Q == (1.0, 5.0, 0.1)
    assert p.goal == (1.0, 2.0, 0.0)
    assert p.dynamics.nx == 3 and p.dynamics.nu == 2


@pytest.mark.parametrize(
    ("kwargs", "field", "value"),
    [
        ({"horizon": 0}, "horizon", 0),
        ({"horizon": -3}, "horizon", -3),
        ({"horizon": 2.5}, "horizon", 2.5),
        ({"dt": 0.0}, "dt", 0.0),
        ({"dt": -0.1}, "dt", -0.1),
        ({"integrator": "rk5"}, "integrator", "rk5"),
        ({"Q": (1.0, 2.0)}, "Q", (1.0, 2.0)),
        ({"R": (-1.0, 1.0)}, "R", [-1.0, 1.0]),
        ({"u_min": (1.0, -1.0), "u_max": (0.5, 1.0)}, "u_min[0]", 1.0),
        ({"state_min": (0, 0, 0), "state_max": (1, -1, 1)}, "state_min[1]", 0.0),
        ({"goal": (0.5, 0.5, 0.0), "obstacles": (Obstacle(0.5, 0.5, 0.1),)}, "goal", [0.5, 0.5, 0.0]),
        ({"goal": (1.0, float("nan"), 0.0)}, "goal", (1.0, float("nan"), 0.0)),
        ({"model": "tricycle"}, "model", "tricycle"),
    ],
)
def test_invalid_fields_name_field_and_value(kwargs, field, value):
    with pytest.raises(ProblemError) as err:
        OcpProblem(**kwargs)
    assert err.value.field == field
    assert field in str(err.value)
    if not (isinstance(value, float) and math.isnan(value)):
        assert repr(value) in str(err.value) or str(value) in str(err.value)


def test_obstacle_radius_must_be_positive():
    with pytest.raises(ProblemError, match=r"obstacle\.radius"):
        Obstacle(0.0, 0.0, 0.0)


def test_goal_touching_but_outside_obstacle_is_allowed():
    p = OcpProblem(goal=(1.0, 0.0, 0.0), robot_radius=0.1, obstacles=(Obstacle(0.0, 0.0, 0.9),))
    assert p.clearance(1.0, 0.0) == pytest.approx(0.0)


def test_clearance_is_boundary_distance():
    p = OcpProblem(robot_radius=0.1, obstacles=(Obstacle(0.0, 0.0, 0.2), Obstacle(3.0, 0.0, 0.5)))
    assert p.clearance(1.0, 0.0) == pytest.approx(0.7)
    assert p.clearance(2.2, 0.0) == pytest.approx(0.2)
    assert OcpProblem().clearance(0.0, 0.0) == math.inf


def test_to_dict_round_trip():
    p = OcpProblem(obstacles=(Obstacle(1, 1, 0.2),), state_min=(-2, -2, -math.inf),
                   state_max=(2, 2, math.inf), terminal_weight=(1, 1, 1))
    assert OcpProblem(**p.to_dict()) == p

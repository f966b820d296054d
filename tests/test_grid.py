import math
from pathlib import Path

import pytest

from mpcbench.bench.define.grid import GridError, load


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(text)
    return path


def test_grid_axes_expand_to_variants(tmp_path):
    g = load(_write(tmp_path, """
solvers = ["ipopt-ms"]
scenarios = ["fig6"]
[[scenario]]
name = "custom"
base = "fig7"
goal = [1.0, 0.5, 0.0]
obstacles = [{x = 0.5, y = 0.25, radius = 0.05}]
[scenario.grid]
horizon = [10, 20]
integrator = ["euler", "rk4"]
"""))
    assert g.solvers == ["ipopt-ms"]
    labels = [s.label for s in g.scenarios]
    assert labels[0] == "fig6"
    assert labels[1:] == [f"custom[horizon={n},integrator={i}]" for n in (10, 20)
                          for i in ("euler", "rk4")]
    custom = g.scenarios[-1]
    assert custom.problem.horizon == 20 and custom.problem.integrator == "rk4"
    assert custom.problem.goal == (1.0, 0.5, 0.0)
    assert custom.problem.u_max[0] == 1.6  # inherited from fig7
    assert len(custom.problem.obstacles) == 1


def test_scenario_from_scratch_with_inf_bounds(tmp_path):
    g = load(_write(tmp_path, """
[[scenario]]
name = "plain"
start = [0.5, 0.5, 0.0]
goal = [1.0, 1.0, 0.0]
state_min = [-2, -2, -inf]
state_max = [2, 2, inf]
solvers = ["ipopt-ss"]
"""))
    (s,) = g.scenarios
    assert s.solvers == ("ipopt-ss",) and s.start == (0.5, 0.5, 0.0)
    assert s.problem.state_min[2] == -math.inf


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("[[scenario]]\nname = 'a'\nhorizn = 3\n", "unknown key 'horizn'"),
        ("[[scenario]]\nname = 'a'\nhorizon = 0\n", "horizon = 0"),
        ("[[scenario]]\nname = 'a'\ndt = -0.2\n", "dt = -0.2"),
        ("[[scenario]]\nname = 'a'\nu_min = [1, -1]\nu_max = [0.5, 1]\n", "u_min[0] = 1.0"),
        ("[[scenario]]\nname = 'a'\nstart = [0.5, 0.5, 0]\nobstacles = [{x = 0.5, y = 0.5, radius = 0.1}]\n",
         "start = [0.5, 0.5, 0.0]"),
        ("[[scenario]]\nname = 'a'\nhorizon = 'ten'\n", "horizon = 'ten'"),
        ("[[scenario]]\nname = 'a'\nsolvers = 'ipopt-ms'\n", "solvers = 'ipopt-ms'"),
        ("[[scenario]]\nname = 'a'\nobstacles = [{x = 1, y = 1}]\n", "needs x, y and radius"),
        ("scenarios = ['fig77']\n", "did you mean fig7"),
        ("scenario = [\n", "malformed TOML"),
        ("colour = 'red'\n", "unknown key 'colour'"),
        ("", "no scenarios"),
        ("[[scenario]]\nname = 'a'\n[[scenario]]\nname = 'a'\n", "defined twice"),
        # generated scenarios are checked without listing them: their labels repeat only so
        ("[[generator]]\nkind = 'random-poses'\nname = 'g'\n[[generator]]\nkind = 'random-poses'\nname = 'g'\n",
         "scenario 'g[0000]' is defined twice"),
        ("[[generator]]\nkind = 'random-poses'\nname = 'g'\n[grid]\nhorizon = [10, 10]\n",
         "scenario 'g[0000,horizon=10]' is defined twice"),
    ],
)
def test_bad_grids_name_file_field_and_value(tmp_path, text, expect):
    path = _write(tmp_path, text)
    with pytest.raises(GridError) as err:
        load(path)
    msg = str(err.value)
    assert str(path) in msg and expect in msg
    assert "\n" not in msg

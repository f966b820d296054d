"""Generated scenarios: deterministic draws, certified placements, bad generators, grids held as recipes."""


import numpy as np
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.define.generators import GeneratorError, generate, reachable
from mpcbench.bench.define.grid import GridError, load
from mpcbench.bench.record.ids import id_strings
from tests.helpers import poses_grid as _grid


@pytest.mark.parametrize("kind", ["random-poses", "obstacle-field", "trap", "narrow-gap"])
def test_generators_are_deterministic_for_a_seed(kind):
    a = [s.config() for s in generate(kind, "g", count=4, seed=3)]
    b = [s.config() for s in generate(kind, "g", count=4, seed=3)]
    c = [s.config() for s in generate(kind, "g", count=4, seed=4)]
    assert a == b and a != c
    assert all(s["seed"] == 3 for s in a)
    assert [s["variant"] for s in a] == ["0000", "0001", "0002", "0003"]


def test_obstacle_fields_have_free_reachable_starts_and_goals():
    for s in generate("obstacle-field", "f", count=10, seed=1, obstacles=6):
        p = s.problem
        assert p.clearance(*s.start[:2]) >= 0.1 and p.clearance(*p.goal[:2]) >= 0.1
        assert reachable(s.start, p.goal, p.obstacles, p.robot_radius, [-1.5, 1.5, -1.5, 1.5])


def test_reachability_sees_a_closed_ring():
    from mpcbench.solvers.problem import Obstacle

    ring = tuple(Obstacle(0.6 * __import__("math").cos(a), 0.6 * __import__("math").sin(a), 0.12)
                 for a in [i * 2 * 3.14159 / 24 for i in range(24)])
    assert not reachable((0.0, 0.0, 0.0), (1.2, 1.2, 0.0), ring, 0.05, [-1.5, 1.5, -1.5, 1.5])
    assert reachable((1.0, 1.2, 0.0), (1.2, 1.2, 0.0), ring, 0.05, [-1.5, 1.5, -1.5, 1.5])


@pytest.mark.parametrize(("table", "expect"), [
    ('kind = "obstacle-field"\nobstacles = 60\nradius = [0.4, 0.5]\nattempts = 3',
     "could not place a free, reachable start and goal"),
    ('kind = "random-poses"\nmin_distance = 9.0\nattempts = 5', "min_distance = 9.0"),
    ('kind = "spiral"', "unknown generator"),
    ('kind = "trap"\ncolour = 1', "colour = 1: not a parameter of 'trap'"),
    ('kind = "random-poses"\ncount = 0', "count = 0"),
])
def test_bad_generators_name_file_field_and_value(tmp_path, table, expect):
    path = tmp_path / "g.toml"
    path.write_text(f"[[generator]]\n{table}\n")
    with pytest.raises(GridError) as err:
        load(path)
    assert str(path) in str(err.value) and expect in str(err.value)


def test_generator_failures_and_missing_scheduler_exit_2(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('[[generator]]\nkind = "random-poses"\nmin_distance = 9.0\nattempts = 2\n')
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert main(["run", "--scenarios", "fig7", "--executor", "dask", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "min_distance = 9.0" in err and "needs --scheduler" in err
    assert not (tmp_path / "o").exists()
    with pytest.raises(GeneratorError):
        generate("trap", "t", count=1, width=-1.0, seed=0, min_distance=0.0)


def test_a_generated_grid_holds_recipes_that_make_the_same_scenarios_and_ids(tmp_path):
    """Generated scenarios are held as recipes (``grid.Draw``) in compact specs (``jobs.Specs``):
    the same scenarios and ids, in the same order, in a few dozen bytes an episode."""
    import gc
    import pickle
    import tracemalloc

    from mpcbench.bench.define.grid import Draw
    from mpcbench.bench.define.scenarios import episode_id
    from mpcbench.bench.execute.jobs import expand
    from mpcbench.bench.record.meta import version

    path = _grid(tmp_path, 300, '"null"', extra="[grid]\nhorizon = [15, 25]\n")

    def made():  # the same scenarios, made and held
        drawn = generate("random-poses", "poses", seed=11, count=300, base="mehrez-free")
        return [s.with_(variant=f"{s.variant},horizon={n}", horizon=n) for s in drawn for n in (15, 25)]

    def held(make):  # bytes per spec that stay allocated once the specs are made
        gc.collect()
        tracemalloc.start()
        specs = make()
        gc.collect()
        size = tracemalloc.get_traced_memory()[0]
        tracemalloc.stop()
        return specs, size / len(specs)

    expand(load(path).scenarios[:2], ["null"]), made()  # fill the caches outside the measurement
    specs, lazy = held(lambda: expand(load(path).scenarios, ["null"]))
    _, full = held(lambda: expand(made(), ["null"]))
    eager = made()
    assert len(specs) == len(eager) == 600 and all(isinstance(s.source, Draw) for s in specs)
    for spec, sc in zip(specs, eager, strict=True):
        assert spec.label == sc.label and spec.scenario.config() == sc.config()
        assert spec.id == episode_id(sc, "null", version())
    assert len(set(specs)) == len(specs)  # hashable, though a recipe's [grid] combinations are dicts
    worker = pickle.loads(pickle.dumps(specs[-1]))  # what a worker gets: the recipe, made there
    assert worker.scenario.config() == eager[-1].config() and worker.id == specs[-1].id
    # measured here: about 23 (16 of them the id) against 680 bytes per episode (EpisodeSpecs with
    # recipes held 220; Specs with a source and a pair index per episode, 30)
    assert lazy < 28 and lazy < full / 10, (lazy, full)
    assert [s.id for s in specs[10:20]] == [s.id for s in list(specs)[10:20]]  # a slice is a view
    keep = np.arange(len(specs)) % 3 == 0
    assert [s.id for s in specs.where(keep)] == [s.id for s, k in zip(specs, keep, strict=True) if k]
    assert id_strings(specs.where(keep).ids) == id_strings(specs.ids[keep])


def test_a_generated_grid_is_held_as_its_plans_not_its_draws(tmp_path):
    """A million generated scenarios are a few objects until one is asked for, in the grid's order."""
    import tracemalloc

    from mpcbench.bench.define.grid import Draw, Draws

    path = tmp_path / "big.toml"
    path.write_text('solvers = ["null"]\n[[scenario]]\nname = "own"\nbase = "mehrez-free"\n'
                    '[[generator]]\nkind = "narrow-gap"\nname = "gaps"\ncount = 250000\nseed = 3\n'
                    'sweep = {gap = [0.4, 0.5]}\n[grid]\nhorizon = [15, 25]\n')
    load(path, 10**7)  # fill the caches outside the measurement
    tracemalloc.start()
    g = load(path, 10**7)
    size = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert len(g.scenarios) == 2 + 2 * 250_000 * 2 and size < 200_000, size  # not 150 bytes a draw
    [own, draws] = g.scenarios.segments
    assert isinstance(draws, Draws) and len(own) == 2
    # the order a list of the draws had: sweep value, then index, then combination
    for k in (0, 1, 2, 3, 499_999, 500_000, 999_999):
        d = g.scenarios[2 + k]
        value, rest = divmod(k, 500_000)
        i, combo = divmod(rest, 2)
        assert isinstance(d, Draw) and (d.i, d.value) == (i, (0.4, 0.5)[value])
        assert d.label == f"gaps[gap={(0.4, 0.5)[value]},{i:04d},horizon={(15, 25)[combo]}]"
    assert [d.label for d in g.scenarios[:6]] == [d.label for _, d in zip(range(6), g.scenarios, strict=False)]
    assert g.scenarios[-1].make().problem.horizon == 25


def test_a_wrong_grid_axis_on_a_generator_is_named_when_the_grid_is_read(tmp_path):
    path = _grid(tmp_path, 3, '"null"', extra="[grid]\nhorizon = [0]\n")
    with pytest.raises(GridError) as err:
        load(path)
    msg = str(err.value)
    assert str(path) in msg and "horizon = 0" in msg and "poses[0000]" in msg and "\n" not in msg

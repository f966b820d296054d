"""A grid's episodes as compact specs: the same episodes, ids and backends as listed one by one."""


import numpy as np
import pytest


def test_specs_held_as_runs_give_the_episodes_expand_lists_in_its_order():
    """Scenarios with backends of their own (the paper's): runs of sources, a subset of a subset,
    negative indices and the backends used, against the specs listed one by one."""
    from mpcbench.bench.api import paper_specs
    from mpcbench.bench.define.scenarios import BUILTIN_SETS
    from mpcbench.bench.execute.jobs import EpisodeSpec, Specs

    specs = paper_specs()
    listed = [EpisodeSpec(sc, solver, "sample") for sc in BUILTIN_SETS["paper"] + BUILTIN_SETS["mehrez"]
              for solver in sc.solvers]

    def key(s: EpisodeSpec) -> tuple[str, str, str, str]:
        return s.label, s.solver, s.quality, s.id

    want = [key(s) for s in listed]
    assert len(specs) == len(want) and len({s for _, s, _, _ in want}) > 1
    assert specs.source.nbytes + specs.pair.nbytes == 6 * len(specs)  # a source and a pair index an episode
    assert [key(s) for s in specs] == want and [key(specs[k]) for k in range(len(specs))] == want
    assert key(specs[-1]) == want[-1] and key(specs[-len(specs)]) == want[0]
    assert [key(s) for s in specs[::-3]] == want[::-3] and [key(s) for s in specs[-5:]] == want[-5:]
    with pytest.raises(IndexError):
        specs[len(specs)]
    keep = np.arange(len(specs)) % 3 != 1
    sub = specs.where(keep)[1::2]
    picked = [w for w, k in zip(want, keep, strict=True) if k][1::2]
    assert [key(s) for s in sub] == picked and key(sub[-1]) == picked[-1]
    assert sub.solvers == list(dict.fromkeys(s for _, s, _, _ in picked))
    assert specs.solvers == list(dict.fromkeys(s for _, s, _, _ in want))
    again = Specs.of(listed)
    assert [key(s) for s in again] == want and again.solvers == specs.solvers
    named = Specs.of([EpisodeSpec(s.source, s.solver, s.quality, f"{k:016x}") for k, s in enumerate(listed)])
    assert named[3].id == f"{3:016x}"  # ids given, not worked out from the scenarios

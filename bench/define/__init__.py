"""What a grid holds.

Scenarios, built-in and from TOML (``scenarios``), generators of scenarios (``generators``)
and grid files with their axes (``grid``). May import ``mpcbench.bench.record`` and
``mpcbench.solvers``; nothing that runs or judges episodes.
"""

"""How a grid runs.

One episode's closed loop (``episode``), the unit of work and its result row (``jobs``), the
isolated worker pool, local or on Dask (``pool``), the runner that fills a run folder
(``runner``), progress lines (``progress``) and the certification of generated scenarios
(``certify``). May import ``record``, ``define`` and ``judge``; the studies, the API and
the CLI build on it.
"""

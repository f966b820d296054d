"""How a run is judged.

Episode metrics (``metrics``), plan quality on the exact NLP (``quality``), the success
verdict and its attribution (``attribution``), and the comparison of two runs (``compare``).
May import ``mpcbench.bench.record`` and ``mpcbench.solvers``; nothing that runs episodes.
"""

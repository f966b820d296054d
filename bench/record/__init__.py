"""What a run records, and where.

The vocabulary of outcomes (``status``), the result schema (``schema``), episode ids
(``ids``), the run folder's tables and batches (``store``), its manifest, lock and seal
(``folder``), the history database (``history``) and run metadata (``meta``). The lowest
floor of ``mpcbench.bench``: it imports only ``mpcbench.solvers``, and every other
subpackage may import it.
"""

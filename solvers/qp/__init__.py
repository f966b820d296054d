"""QP routes for the linearized MPC problem: one small module per route.

Every route solves the same QP, written once in ``forms.py`` in two shapes: the sparse
multiple-shooting form (states and controls, fixed sparsity pattern) and the condensed form
(controls only, states eliminated through the linearized dynamics). Which route gets which
form, with which settings and quirks, is data in ``solvers.registry.QP_ROUTES``.
"""

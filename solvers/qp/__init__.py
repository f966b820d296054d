"""QP routes for the linearized MPC problem: one small module per route.

Every route solves the same QP, written once in ``forms.py`` in two shapes: the sparse
multiple-shooting form (states and controls, fixed sparsity pattern) and the condensed form
(controls only, states eliminated through the linearized dynamics).
"""

# Which QP each qpsolvers solver gets. Dense active-set solvers (daqp, quadprog) and ProxQP's
# dense backend are built for small dense QPs; the interior-point and first-order solvers for
# sparse ones. HiGHS's active-set QP solver reports a solve error on the sparse form (its
# Hessian is only semidefinite: x_N carries no weight) and solves the condensed one.
CONDENSED = frozenset({"daqp", "quadprog", "proxqp", "highs"})


def form_of(solver: str) -> str:
    """``"condensed"`` or ``"sparse"``: the QP form the qpsolvers ``solver`` is given."""
    return "condensed" if solver in CONDENSED else "sparse"

"""What is compared: the shared optimal control problem and the backends that solve it.

This layer knows nothing of scenarios, files or reports.
"""

from mpcbench.solvers.base import Backend, SolverNotFound, StepResult, StepStatus
from mpcbench.solvers.problem import Obstacle, OcpProblem, ProblemError

__all__ = ["Backend", "Obstacle", "OcpProblem", "ProblemError", "SolverNotFound", "StepResult", "StepStatus"]

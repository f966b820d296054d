import math

import numpy as np
import pytest

from bench.scenarios import builtin


@pytest.fixture
def fig7():
    return builtin("fig7")[0]


@pytest.fixture
def fig7_start(fig7):
    return np.array(fig7.start), np.array(fig7.problem.goal)


PI = math.pi

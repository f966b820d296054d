import math

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin


@pytest.fixture
def fig7():
    return builtin("fig7")[0]


@pytest.fixture
def fig7_start(fig7):
    return np.array(fig7.start), np.array(fig7.problem.goal)


PI = math.pi


@pytest.fixture(autouse=True)
def _history_in_tmp(tmp_path, monkeypatch):
    """Runs made by tests record their history in a temporary database, not in the project."""
    monkeypatch.setenv("MPCBENCH_HISTORY", str(tmp_path / "history.sqlite"))

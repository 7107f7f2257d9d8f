"""Shared fixtures: the paper's CartSpring settings."""

import numpy as np
import pytest

PAPER_POLES = (-0.12 * np.arange(10, 16)).tolist()  # p_b of Sec. IV.A


@pytest.fixture
def paper_poles():
    return list(PAPER_POLES)

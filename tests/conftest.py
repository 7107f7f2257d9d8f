"""Shared fixtures: the paper's CartSpring settings; headless rendering."""

import os

import numpy as np
import pytest

# check_env renders every mode in metadata, "human" included: keep pygame off any real display.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

PAPER_POLES = (-0.12 * np.arange(10, 16)).tolist()  # p_b of Sec. IV.A


@pytest.fixture
def paper_poles():
    return list(PAPER_POLES)

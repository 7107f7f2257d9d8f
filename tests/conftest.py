"""Shared fixtures: the paper's CartSpring settings; headless rendering."""

import os

import pytest

from safe_envs.paper import CART_SPRING_POLES

# check_env renders every mode in metadata, "human" included: keep pygame off any real display.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

PAPER_POLES = list(CART_SPRING_POLES)  # p_b of Sec. IV.A


@pytest.fixture
def paper_poles():
    return list(PAPER_POLES)

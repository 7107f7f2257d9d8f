"""Works wherever Gymnasium goes: light imports, pickled plants, environments and filters, process-based vector
environments and Ray."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]  # the fresh processes import this checkout's packages

HEAVY = ("control", "matplotlib", "pygame", "torch")


@pytest.mark.parametrize("statement", [
    "import safe_envs",
    "import wrappers",
    "import safe_envs, wrappers, gymnasium as gym; gym.make('CartSpring-v0'); gym.make('ElasticTwoLink-v0')",
])
def test_importing_and_making_the_envs_leaves_heavy_modules_out(statement):
    """python-control, matplotlib, pygame and torch are imported only where they are used (placing gains, plots,
    rendering, PPO): not by importing the packages or making the environments."""
    check = f"{statement}; import sys; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    completed = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True, cwd=ROOT)
    assert completed.stdout.split() == []


def test_placing_gains_imports_python_control():
    """The other side of the test above: the check sees python-control once a filter places its gains."""
    check = ("import sys, gymnasium as gym, wrappers; wrappers.ECBFSafetyWrapper(gym.make('CartSpring-v0'), "
             "poles=[-1, -2, -3, -4, -5, -6]); print('control' in sys.modules)")
    completed = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True, cwd=ROOT)
    assert completed.stdout.split() == ["True"]

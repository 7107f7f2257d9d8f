"""Shared fixtures: the paper's CartSpring settings; headless rendering; results computed once per session."""

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from safe_envs.paper import CART_SPRING_POLES

# check_env renders every mode in metadata, "human" included: keep pygame off any real display.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

PAPER_POLES = list(CART_SPRING_POLES)  # p_b of Sec. IV.A
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def paper_poles():
    return list(PAPER_POLES)


def computed_once(tmp_path_factory, name: str, compute):
    """``compute(folder)`` -> a JSON-able value, run once per test session even under pytest-xdist, whose workers
    would each run a module-scoped fixture again (a minute each for train.py's and the benchmarks' runs): the first
    worker computes it in a folder all workers share, under a lock, and the others read its result and folder.
    Without xdist (or without ``fcntl``) it simply computes. Returns (value, folder)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    try:
        import fcntl
    except ImportError:  # not POSIX: each worker computes its own
        worker = None
    if worker is None:
        folder = tmp_path_factory.mktemp(name)
        return compute(folder), folder
    shared = tmp_path_factory.getbasetemp().parent  # the session's folder, above each worker's
    folder, result = shared / name, shared / f"{name}.json"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if result.exists():
            return json.loads(result.read_text()), folder
        folder.mkdir(exist_ok=True)
        value = compute(folder)
        result.write_text(json.dumps(value))
        return value, folder


def script_module(name: str):
    """The script ``scripts/<name>.py`` as a module of this process (its main(argv) called directly)."""
    import importlib

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(ROOT / "scripts"))


def run_script(name, *args, fresh=False):
    """Run ``scripts/<name>`` with ``args``: as a user does, in a fresh interpreter (``fresh=True``), or its
    ``main(argv)`` in this process (the same code, seconds of imports spared); ``.stdout`` is what it printed."""
    if fresh:
        return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *args], capture_output=True, text=True,
                              check=True, timeout=300)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        script_module(name.removesuffix(".py")).main(list(args))
    return SimpleNamespace(stdout=printed.getvalue())

"""The sampling and model-error sweeps end to end, on tiny configurations: table, JSON, and the effects they measure."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import run_script

pytestmark = pytest.mark.slow  # every test here runs a script's whole main

ROOT = Path(__file__).resolve().parents[1]


def test_sampling_sweep_both_environments(tmp_path):
    """CartSpring-v0 holds its limit at 5 ms; a 0.5 s period breaks the ECBF; the arm runs with RK4 substeps."""
    completed = run_script("sweep_sampling.py", "--env", "CartSpring-v0", "--dts", "0.005", "0.5", "--margins", "0",
                           "--horizon", "8", "--out", str(tmp_path))
    assert "largest breach [m]" in completed.stdout
    report = json.loads((tmp_path / "sampling.json").read_text())
    fine, coarse = report["runs"]
    assert (fine["dt"], coarse["dt"]) == (0.005, 0.5) and report["horizon"] == 8.0
    assert fine["max_breach"] == 0.0 and fine["violation_steps"] == 0 and fine["infeasible_steps"] > 0
    assert coarse["max_breach"] > 0.1 and coarse["max_breach_between"] >= coarse["max_breach"]
    assert fine["max_breach_between"] == 0.0  # the exact ZOH trajectory between instants stays inside too
    # The arm at a 5 ms period, 4 s (the CLF-QP's swing reaches the limit after 2.2 s): the held torque carries the
    # end effector past the limit (about 1 mm), and the 5 mm margin of train.py and reproduce_fig4.py removes it.
    run_script("sweep_sampling.py", "--env", "ElasticTwoLink-v0", "--dts", "0.005", "--horizon", "4",
               "--margins", "0", "0.005", "--out", str(tmp_path))
    bare, with_margin = json.loads((tmp_path / "sampling.json").read_text())["runs"]
    assert bare["substeps"] == 10 and bare["steps"] == 800 and (bare["margin"], with_margin["margin"]) == (0, 0.005)
    assert bare["max_breach"] > 1e-4 and bare["violation_steps"] > 0
    assert with_margin["max_breach"] == 0.0 and with_margin["violation_steps"] == 0
    assert bare["max_breach_between"] != bare["max_breach_between"]  # NaN: only the instants are recorded


def test_model_error_sweep_breach_and_margin(tmp_path):
    """docs/reliability.md's claim over +-20 %: a model that believes the chain responds faster (carts 20 % lighter,
    springs 20 % stiffer) breaches the limit, by 0.15 and 0.11 m; a slower one does not; the recommended 0.15 m
    margin holds all four."""
    run_script("sweep_model_error.py", "--env", "CartSpring-v0", "--parameters", "masses", "stiffness", "--scales",
               "0.8", "1.0", "1.2", "--margins", "0", "0.15", "--out", str(tmp_path))
    runs = {(r["parameter"], r["scale"], r["margin"]): r
            for r in json.loads((tmp_path / "model_error.json").read_text())["runs"]}
    assert set(runs) == {(parameter, scale, margin) for parameter, scale in
                         [("none (exact)", 1.0), ("masses", 0.8), ("masses", 1.2), ("stiffness", 0.8),
                          ("stiffness", 1.2)] for margin in (0.0, 0.15)}
    assert 0.1 < runs["masses", 0.8, 0.0]["max_breach"] < 0.2
    assert 0.1 < runs["stiffness", 1.2, 0.0]["max_breach"] < 0.2
    for key in [("none (exact)", 1.0, 0.0), ("masses", 1.2, 0.0), ("stiffness", 0.8, 0.0)]:
        assert runs[key]["violation_steps"] == 0, key
    assert all(run["violation_steps"] == 0 for (_, _, margin), run in runs.items() if margin == 0.15)


def test_model_error_sweep_rejects_unknown_parameters(tmp_path):
    completed = subprocess.run([sys.executable, str(ROOT / "scripts" / "sweep_model_error.py"), "--env",
                                "CartSpring-v0", "--parameters", "damping", "--out", str(tmp_path)],
                               capture_output=True, text=True, timeout=120)
    assert completed.returncode != 0 and "has no parameters ['damping']" in completed.stderr

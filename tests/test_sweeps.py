"""The sampling and model-error sweeps end to end, on tiny configurations: table, JSON, and the effects they measure."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_script(name, *args):
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / name), *args], capture_output=True, text=True, check=True, timeout=300
    )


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
    run_script("sweep_sampling.py", "--env", "ElasticTwoLink-v0", "--dts", "0.002", "--horizon", "0.2",
               "--margins", "0.005", "--out", str(tmp_path))
    (arm,) = json.loads((tmp_path / "sampling.json").read_text())["runs"]
    assert arm["substeps"] == 4 and arm["steps"] == 100 and arm["margin"] == 0.005
    assert arm["max_breach_between"] != arm["max_breach_between"]  # NaN: only the instants are recorded


def test_model_error_sweep_breach_and_margin(tmp_path):
    """Carts 20 % lighter in the model than in the plant: the limit is breached by 0.15 m; the
    recommended 0.15 m margin (zero violations over the +-20 % sweep) holds."""
    run_script("sweep_model_error.py", "--env", "CartSpring-v0", "--parameters", "masses", "--scales", "0.8", "1.0",
               "--margins", "0", "0.15", "--out", str(tmp_path))
    runs = json.loads((tmp_path / "model_error.json").read_text())["runs"]
    assert [(r["parameter"], r["scale"], r["margin"]) for r in runs] == [
        ("none (exact)", 1.0, 0.0), ("none (exact)", 1.0, 0.15), ("masses", 0.8, 0.0), ("masses", 0.8, 0.15)]
    exact, _, wrong, wrong_with_margin = runs
    assert exact["violation_steps"] == 0 and wrong_with_margin["violation_steps"] == 0
    assert 0.1 < wrong["max_breach"] < 0.2


def test_model_error_sweep_rejects_unknown_parameters(tmp_path):
    completed = subprocess.run([sys.executable, str(ROOT / "scripts" / "sweep_model_error.py"), "--env",
                                "CartSpring-v0", "--parameters", "damping", "--out", str(tmp_path)],
                               capture_output=True, text=True, timeout=120)
    assert completed.returncode != 0 and "has no parameters ['damping']" in completed.stderr

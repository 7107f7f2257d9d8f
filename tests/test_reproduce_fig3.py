"""The Fig. 3 script end to end: table, JSON and PNG."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_script_writes_table_json_and_png(tmp_path):
    completed = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reproduce_fig3.py"), "--limits", "3.0", "3.15",
         "--horizon", "12", "--out", str(tmp_path)],
        capture_output=True, text=True, check=True, timeout=120,
    )
    assert "CLF-QP" in completed.stdout and "ECBF-CLF-QP" in completed.stdout
    runs = json.loads((tmp_path / "fig3.json").read_text())["runs"]
    clf, *ecbf = runs
    assert clf["controller"] == "CLF-QP" and clf["peak_x3"] > 3.15 and clf["violation_steps"] > 0
    assert [r["x3_max"] for r in ecbf] == [3.0, 3.15]
    for r in ecbf:
        assert r["peak_x3"] <= r["x3_max"] and r["violation_steps"] == 0
    png = tmp_path / "fig3_cart_spring.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

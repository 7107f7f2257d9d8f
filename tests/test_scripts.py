"""The scripts end to end (Fig. 3, Fig. 4, the battery, the certified share): tables, JSON and PNGs; bad options."""

import json
from pathlib import Path

import pytest

from tests.conftest import run_script, script_module

pytestmark = pytest.mark.slow  # every test here runs a script's whole main

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_fig3_script_writes_table_json_and_png(tmp_path):
    completed = run_script("reproduce_fig3.py", "--limits", "3.0", "3.15", "--horizon", "12", "--out", str(tmp_path),
                           fresh=True)  # one script as a user runs it
    assert "CLF-QP" in completed.stdout and "ECBF-CLF-QP" in completed.stdout
    runs = json.loads((tmp_path / "fig3.json").read_text())["runs"]
    clf, *ecbf = runs
    assert clf["controller"] == "CLF-QP" and clf["peak_x3"] > 3.15 and clf["violation_steps"] > 0
    assert [r["x3_max"] for r in ecbf] == [3.0, 3.15]
    for r in ecbf:
        assert r["peak_x3"] <= r["x3_max"] and r["violation_steps"] == 0
    assert (tmp_path / "fig3_cart_spring.png").read_bytes()[:8] == PNG_SIGNATURE


def test_fig4_script_writes_table_json_and_png(tmp_path):
    """A short horizon (3 s): the CLF-QP has already passed through the bottom, the ECBF-CLF-QP held; and
    --perturbed-starts: the default start and moved ones per limit, with counts that agree with the runs."""
    completed = run_script("reproduce_fig4.py", "--limits", "-0.8", "--horizon", "3", "--perturbed-starts", "2",
                           "--perturbation", "1e-6", "--out", str(tmp_path))
    assert "lowest p2y" in completed.stdout and "starts per limit" in completed.stdout
    report = json.loads((tmp_path / "fig4.json").read_text())
    assert report["margin"] == 0.005 and report["poles"] == [-5.0, -5.5, -6.0, -10.0]
    clf, ecbf = report["runs"]
    assert clf["controller"] == "CLF-QP" and clf["lowest_p2y"] < -1.5 and clf["violation_steps"] > 0
    assert ecbf["lowest_p2y"] >= -0.8 and ecbf["violation_steps"] == 0 and ecbf["finite"]
    assert (tmp_path / "fig4_elastic_two_link.png").read_bytes()[:8] == PNG_SIGNATURE
    ensemble = report["perturbed_starts"]
    assert ensemble["perturbation"] == 1e-6
    (limit,) = ensemble["limits"]
    assert limit["p2y_min"] == -0.8 and limit["starts"] == 2 and len(limit["runs"]) == 2
    safe = sum(run["violation_steps"] == 0 and run["infeasible_steps"] == 0 for run in limit["runs"])
    assert limit["safe"] == safe and limit["safe_and_reached"] <= safe
    # The default start first: the same run as the table's ECBF-CLF-QP row.
    assert limit["runs"][0]["lowest_p2y"] == ecbf["lowest_p2y"]
    assert limit["runs"][1]["lowest_p2y"] != ecbf["lowest_p2y"]  # moved by 1e-6: not the same run


def test_safety_battery_writes_its_table_and_the_bare_ecbf_breaches(tmp_path):
    """A small battery on CartSpring-v0: the certified filter never breaches; on the same seeds the bare ECBF does
    (from the resonant square wave at a random certified start), and the table lands between the page's markers."""
    page = tmp_path / "safety.md"
    page.write_text("# page\n<!-- battery:begin -->\nold\n<!-- battery:end -->\ntail\n")
    run_script("safety_battery.py", "--env", "CartSpring-v0", "--random-starts", "1", "--cart-horizon", "12",
               "--search", "1", "--seed", "0", "--out", str(tmp_path), "--write-docs", str(page))
    report = json.loads((tmp_path / "battery.json").read_text())
    assert {r["filter"] for r in report["rows"]} == {"certified", "bare ECBF"}
    certified = [r for r in report["rows"] if r["filter"] == "certified"]
    bare = [r for r in report["rows"] if r["filter"] == "bare ECBF"]
    assert certified and all(r["violations"] == 0 and r["between"] == 0 for r in certified)
    assert any(r["violations"] + r["between"] > 0 for r in bare)
    text = page.read_text()
    assert "old" not in text and text.endswith("tail\n") and "python scripts/safety_battery.py --env" in text
    assert "episodes breached" in text


def test_safety_battery_runs_the_certificate_variants_it_is_asked_for(tmp_path):
    """--blend-steps and --cart-backup-horizon add their filters to the same episodes (short ones here: the
    variants' safety is the certificate's tests' and the full battery's, docs/safety.md)."""
    run_script("safety_battery.py", "--env", "CartSpring-v0", "--random-starts", "0", "--cart-horizon", "3",
               "--search", "0", "--seed", "0", "--blend-steps", "2", "--cart-backup-horizon", "48",
               "--out", str(tmp_path))
    rows = json.loads((tmp_path / "battery.json").read_text())["rows"]
    assert {r["filter"] for r in rows} == {"certified", "certified, blend 2", "certified, backup horizon 48 s",
                                           "bare ECBF"}
    assert all(r["violations"] == 0 and r["between"] == 0 for r in rows if r["filter"] != "bare ECBF")


def test_certified_share_script(tmp_path):
    run_script("certified_share.py", "--samples", "40", "--model-error", "0.05", "--out", str(tmp_path))
    rows = json.loads((tmp_path / "certified_share.json").read_text())
    assert [(r["env"], r["model_error"]) for r in rows] == [("CartSpring-v0", 0.0), ("CartSpring-v0", 0.05),
                                                            ("ElasticTwoLink-v0", 0.0)]
    for row in rows:
        assert row["certified_outside"] == 0 and row["outside"] > 0  # never certified outside the safe set
        assert row["certified_share"] > (0.5 if row["model_error"] == 0 else 0.1)


def test_model_error_battery_script(tmp_path, capsys):
    run_script("model_error_battery.py", "--declared", "0.02", "--truths", "random", "--policies", "push", "CLF-QP",
               "--sensors", "exact", "biased", "--steps", "25", "--out", str(tmp_path))
    rows = json.loads((tmp_path / "model_error_battery.json").read_text())
    assert [(r["truth"], r["sensor"], r["policy"]) for r in rows] == [
        ("random", "exact", "push"), ("random", "exact", "CLF-QP"), ("worst", "biased", "push"),
        ("worst", "biased", "CLF-QP")]
    for row in rows:  # truths within the box, sensors within the bound: never below, never flagged
        assert row["below"] == 0 and row["mismatch"] == 0 and 0 <= row["backup_share"] <= 1
    with pytest.raises(SystemExit):
        script_module("model_error_battery").main(["--state-error", "-1", "0", "--out", str(tmp_path)])
    assert "--state-error must be two bounds >= 0" in capsys.readouterr().err


def test_battery_and_backup_cbf_rows_reject_bad_options(capsys):
    """Bad values of the certificate variants' options stop the scripts with a message naming the option."""

    import pytest

    battery, rows = script_module("safety_battery"), script_module("backup_cbf_rows")
    for module, argv, message in ((battery, ["--cart-backup-horizon", "0"], "--cart-backup-horizon must be"),
                                  (battery, ["--cart-backup-horizon", "nan"], "--cart-backup-horizon must be"),
                                  (rows, ["--gammas", "0.1", "1.5"], "--gammas must lie in (0, 1]")):
        with pytest.raises(SystemExit):
            module.main(argv)
        assert message in capsys.readouterr().err

"""benchmarks/rollout_compilers.py at a tiny size: the four compiled forms of the certificate's rollout (numba's
kernel, numpy, sympy's C code, casadi) end in the same state, so numba's generated kernel is checked against three
independent translations of the same sympy model; and the table writer keeps its format."""

import shutil

import pytest

pytest.importorskip("casadi")

from agents.report import format_markdown
from benchmarks.rollout_compilers import COLUMNS, rollout_compilers, rows  # noqa: E402


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_every_compiled_rollout_ends_where_numbas_does(tmp_path):
    results = rollout_compilers(steps=40, repeats=1, numpy_steps=10, cold=False)
    versions = results["versions"]
    assert set(versions) == {"numba (wrappers.certificate)", "numpy (lambdify, Python loop)",
                             "C (sympy.ccode, cc -O2, ctypes)", "casadi (SX, mapaccum)"}
    for name, entry in versions.items():
        assert entry["max_deviation"] <= 1e-10, (name, entry)
        assert entry["per_step_us"] > 0
    lines = format_markdown(rows(results), COLUMNS).splitlines()
    assert lines[0].startswith("| compiler |") and len(lines) == 2 + len(versions)
    assert "not measured" in lines[2]  # numba's cold compilation was skipped

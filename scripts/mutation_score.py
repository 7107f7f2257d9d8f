"""The suite's power on the filter's core: the share of mutants of its four modules that the fast tests kill.

    python scripts/mutation_score.py --label before --tests tests/test_qp.py tests/test_ecbf.py \
        tests/test_lie_derivatives.py tests/test_safety_filter.py tests/test_certificate.py
    python scripts/mutation_score.py --label after --rerun-survivors-of before --write-docs docs/reliability.md
    python scripts/mutation_score.py --label fresh --per-module 50 --seed 1     # a new sample, all of TESTS

mutmut (the ``mutation`` extra) mutates ``wrappers/qp.py``, ``ecbf.py``, ``filter_core.py`` and
``certificate.py`` (an operator, a constant, a comparison, a call's argument at a time) in a scratch copy of the
packages and the chosen test files under ``--workdir`` (default ``results/mutation``, git-ignored), so nothing in
the working tree changes. mutmut runs for each mutant only the tests that reach the mutated function, with ``-x``.
All mutants of a module are generated; a seeded random sample of ``--per-module`` of them is run (the same names
for the same source and seed). ``--rerun-survivors-of LABEL`` takes a stored run's sample and reruns only what it
did not kill. The share killed gets a Clopper-Pearson 95 % interval (``scipy.stats.binomtest``); timed-out
mutants are left out of it, and so are those judged equivalent (no input can tell them from the original), listed
in ``EQUIVALENT`` with the reason; the last column counts those as survivors instead. Each run is stored under its
``--label`` in ``docs/mutation_score.json``; the docs table shows every stored run. The surviving mutants' diffs go
to ``<workdir>/<label>/survivors.txt``.

The generated numba kernels of mutated certificates are compiled into ``<workdir>/numba-cache``
(``ECBF_CACHE_DIR``), seeded from ``~/.cache/ecbf-safe-control``, so the user's cache holds no mutant's kernel.
Every job runs under ``nice -n 19``. This is a measurement, not a CI gate.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agents.report import format_markdown, table, text, write_block  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODULES = ["wrappers/qp.py", "wrappers/ecbf.py", "wrappers/filter_core.py", "wrappers/certificate.py"]
# The tests that exercise the core and run in seconds; the gap tests are the ones written from this script's
# survivors (tests/test_mutation_gaps.py).
TESTS = ["tests/test_qp.py", "tests/test_ecbf.py", "tests/test_lie_derivatives.py", "tests/test_safety_filter.py",
         "tests/test_certificate.py", "tests/test_mutation_gaps.py"]
# Tests over 2.5 s each (long closed loops, check_env, the arm's torque sweeps): left out so that one mutant's run
# stays within seconds; the cheaper tests of the same files reach the same functions.
SLOW = ["cart_backup_set_is_invariant_unsaturated", "constant_torque_on_the_arm", "certified_ecbf_clf_qp_keeps_fig3",
        "quadratic_user_barriers_on_the_arm", "check_env_passes_wrapped", "filter_wraps_a_controller"]
SLOW_IDS = ["tests/test_safety_filter.py::test_user_barriers_with_the_environments_own[0.0005]"]
# Tests that cannot pass under mutmut: its trampoline adds a frame between the caller and the mutated function, so
# a warning's stack level names trampoline.py instead of the caller's file. Left out of every run.
TRAMPOLINE_BLIND = ["the_corollary2_warning_points_at_the_callers_reset"]
# Mutants that no input can distinguish from the original, each with the reason (judged by reading the diff).
EQUIVALENT: dict[str, str] = {
    "wrappers.qp.x_project_onto_halfspace_box__mutmut_126":
        "a bound below the row's least value over the box clipped to 2 below it instead of 1: either way every "
        "point of the box meets the row, and the answers are the same",
    "wrappers.qp.xǁSafetyQPǁsolve__mutmut_180":
        "a non-square cost matrix sent to np.linalg.solve, which refuses it (LinAlgError, returned as None), and "
        "then to the same least squares",
    "wrappers.safety_filter.xǁECBFSafetyWrapperǁ__init____mutmut_123":
        "the upper action bound kept in the action space's dtype: SafetyQP and BackupCertificate, its only users, "
        "convert it to float64, which holds a float32 exactly",
    "wrappers.safety_filter.xǁECBFSafetyWrapperǁ__init____mutmut_118":
        "the lower action bound kept in the action space's dtype: SafetyQP and BackupCertificate, its only users, "
        "convert it to float64, which holds a float32 exactly",
    "wrappers.qp.xǁSafetyQPǁ_projection__mutmut_21":
        "the rows kept in their own dtype: integer rows only meet float64 arrays in products and divisions, "
        "which give the same float64 numbers",
    "wrappers.certificate.xǁBackupCertificateǁplan_barriers__mutmut_44":
        "an integer action handed to the compiled kernel as int64 (numba compiles a second specialisation): its "
        "arithmetic promotes it to float64, so the plan is the same",
    "wrappers.safety_filter.xǁECBFSafetyWrapperǁpropose__mutmut_85":
        "passes the nominal array as the list `free`: a safe nominal then comes back as an equal copy rather than "
        "the array itself (same values, only `is` tells them apart)",
    "wrappers.qp.xǁSafetyQPǁ_projection__mutmut_40":
        "sends a bound of shape (1, 1) to the closed form instead of piqp: the same problem, the answers agree to "
        "piqp's tolerance (test_closed_form_matches_piqp); only `iterations` differs",
    "wrappers.qp.x__on_row__mutmut_42":
        "a second lam = 0 among the sorted kinks: the crossing segment's index moves by one with it, its ends "
        "stay the same",
    "wrappers.qp.x__projection_onto_row__mutmut_22":
        "`low < entry` for `low <= entry`: a projection exactly on a lower bound takes the walk, which ends on "
        "the segment where every entry is free and makes the same division",
    "wrappers.certificate.x__function__mutmut_22":
        "the renamed symbols lose `real=True`: the expressions are already built on real symbols, and the "
        "printed code computes the same numbers",
    "wrappers.certificate.x__function__mutmut_33":
        "the common subexpressions named `None0, None1, ...` instead of `t_0, t_1, ...` in the generated source: "
        "other names, the same code",
    "wrappers.certificate.xǁBackupCertificateǁ_source__mutmut_115":
        "the generated `barriers` function's argument named `XXxXX` instead of `x` (and its locals with it): "
        "the same function",
    "wrappers.certificate.x__step_source__mutmut_71":
        "the generated `dynamics` function's input argument named `U` instead of `u`: the same function",
    "wrappers.certificate.xǁBackupCertificateǁ_source__mutmut_101":
        "the generated `anchors` function's argument named `XXxXX` instead of `x`: the same function",
    "wrappers.safety_filter.xǁECBFSafetyWrapperǁ__init____mutmut_11":
        "records `barrier=None` for the spec, which the constructor overwrites two lines later with the "
        "recorded barriers",
    "wrappers.ecbf.xǁExponentialCBFǁ__init____mutmut_38":
        "`np.asarray(..., dtype=None)` of python-control's gains, which are already a float array",
    "wrappers.ecbf.xǁExponentialCBFǁ__init____mutmut_75":
        "the output-coefficient loop from i = 0: that pass adds the last row, still all zeros, to the first",
    "wrappers.ecbf.xǁExponentialCBFǁ__init____mutmut_40":
        "`np.asarray(...)` without `dtype=float` of python-control's gains, which are already a float array",
}
COLUMNS = [("label", "run", "s"), ("module", "module", "s"), ("generated", "mutants", "d"),
           ("sampled", "sampled", "d"), ("killed", "killed", "d"), ("timeout", "timed out (left out)", "d"),
           ("survived", "survived", "d"), ("no_tests", "no test reaches it", "d"),
           ("equivalent", "equivalent", "d"), ("score", "killed share", ".2f"), ("ci", "95 % CI", "[{0:.2f}, {1:.2f}]"),
           ("raw", "share, equivalents as survivors", ".2f")]


def _mutmut_config(tests) -> str:
    """The [tool.mutmut] table of the scratch copy."""
    strings = lambda items: "[" + ", ".join(json.dumps(str(i)) for i in items) + "]"  # noqa: E731
    left_out = " or ".join(SLOW + TRAMPOLINE_BLIND)
    args = ["-p", "no:cacheprovider", *(f"--deselect={i}" for i in SLOW_IDS), "-k", f"not ({left_out})"]
    return "\n".join(["[tool.mutmut]", 'source_paths = ["wrappers"]', f"only_mutate = {strings(MODULES)}",
                      'also_copy = ["safe_envs/", "agents/", "benchmarks/"]',
                      f"pytest_add_cli_args_test_selection = {strings(tests)}",
                      f"pytest_add_cli_args = {strings(args)}", ""])


def prepare(copy: Path, tests) -> None:
    """A scratch project at ``copy``: the four packages, the chosen tests with their conftest, a pyproject."""
    if copy.exists():
        shutil.rmtree(copy)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package in ("wrappers", "safe_envs", "agents", "benchmarks"):  # benchmarks: a gap test's exact gains
        shutil.copytree(ROOT / package, copy / package, ignore=ignore)
    (copy / "tests").mkdir()
    for name in ["tests/conftest.py", *tests]:
        shutil.copy2(ROOT / name, copy / name)
    pytest_table = ROOT.joinpath("pyproject.toml").read_text().split("[tool.pytest.ini_options]")[1].split("\n[")[0]
    (copy / "pyproject.toml").write_text("[tool.pytest.ini_options]" + pytest_table + "\n" + _mutmut_config(tests))


def mutmut(copy: Path, env: dict, *args: str, check: bool = True) -> str:
    """``mutmut args`` in ``copy`` under ``nice -n 19``; its output, also appended to ``<copy>.log``."""
    log = copy.with_name(copy.name + ".log")
    with open(log, "a") as handle:
        handle.write(f"\n$ mutmut {' '.join(args)}\n")
        handle.flush()
        offset = handle.tell()
        code = subprocess.run(["nice", "-n", "19", sys.executable, "-m", "mutmut", *args], cwd=copy, env=env,
                              stdout=handle, stderr=subprocess.STDOUT).returncode
    with open(log) as handle:
        handle.seek(offset)
        output = handle.read()
    if check and code != 0:
        raise RuntimeError(f"mutmut {' '.join(args[:3])} failed ({code}); see {log}:\n{output[-3000:]}")
    return output


def statuses(copy: Path, env: dict) -> dict[str, str]:
    """Every generated mutant's name and status (``not checked`` until run)."""
    lines = mutmut(copy, env, "results", "--all", "true").splitlines()
    return dict(m.groups() for m in (re.match(r"\s+(\S+): (.+)$", line) for line in lines) if m)


def module_of(name: str) -> str:
    return next(m for m in MODULES if name.startswith(m[:-3].replace("/", ".") + "."))


def grouped(names) -> dict[str, list[str]]:
    return {m: sorted(n for n in names if module_of(n) == m) for m in MODULES}


def draw(names, per_module: int, seed: int) -> dict[str, list[str]]:
    """A seeded sample of ``per_module`` mutant names per module (all of them when fewer)."""
    rng = np.random.default_rng(seed)
    sample = {}
    for module in MODULES:
        pool = sorted(n for n in names if module_of(n) == module)
        picked = rng.choice(len(pool), size=min(per_module, len(pool)), replace=False)
        sample[module] = sorted(pool[i] for i in picked)
    return sample


def _share(detected: int, trials: int) -> tuple[float, list[float]]:
    """The share detected and its Clopper-Pearson 95 % interval (NaN without trials)."""
    if not trials:
        return float("nan"), [float("nan"), float("nan")]
    low, high = binomtest(detected, trials).proportion_ci(0.95, method="exact")
    return detected / trials, [float(low), float(high)]


def summarise(label: str, generated: dict, sample: dict, status: dict) -> list[dict]:
    """One row per module and one for all four. A timed-out mutant is left out of the share: on this machine a
    mutated code generator recompiles the certificate's kernels for every test, so a timeout says nothing about
    the tests."""
    rows = []
    for module in [*MODULES, "all four"]:
        names = [n for m in MODULES for n in sample[m]] if module == "all four" else sample[module]
        counted = [n for n in names if n not in EQUIVALENT]
        count = {s: sum(status[n] == s for n in counted) for s in ("killed", "timeout", "survived", "no tests")}
        trials = len(counted) - count["timeout"]
        score, interval = _share(count["killed"], trials)
        raw = count["killed"] / (len(names) - sum(status[n] == "timeout" for n in names) or float("nan"))
        rows.append({"label": label, "module": module, "sampled": len(names), "killed": count["killed"], "raw": raw,
                     "timeout": count["timeout"], "survived": count["survived"], "no_tests": count["no tests"],
                     "equivalent": len(names) - len(counted), "other": trials - count["killed"] - count["survived"]
                     - count["no tests"], "score": score, "ci": interval,
                     "generated": sum(generated.values()) if module == "all four" else generated[module]})
    return rows


def run(label: str, tests, per_module: int, seed: int, workdir: Path, max_children: int,
        previous: dict | None = None) -> dict:
    """One measurement. With ``previous`` (a stored run): its sample, rerunning only the mutants it did not kill
    (more tests cannot make a killed mutant survive: the tests that killed it still run, and fail)."""
    start = time.time()
    copy = workdir / label
    prepare(copy, tests)
    copy.with_name(label + ".log").unlink(missing_ok=True)
    cache = workdir / "numba-cache"
    user_cache = Path.home() / ".cache" / "ecbf-safe-control"
    if not cache.exists() and user_cache.is_dir():
        shutil.copytree(user_cache, cache)  # copy2 keeps the mtimes numba's index checks
    env = {**os.environ, "ECBF_CACHE_DIR": str(cache), "PYTHONPATH": "", "PYTHONHASHSEED": "0"}
    # A name that matches nothing: mutmut generates every mutant and records which tests reach which function, then
    # stops; the sample is drawn from the generated names.
    mutmut(copy, env, "run", "--max-children", str(max_children), "no-such-mutant", check=False)
    names = list(statuses(copy, env))
    if not names:
        raise RuntimeError(f"mutmut generated no mutants in {copy}")
    generated = {m: sum(module_of(n) == m for n in names) for m in MODULES}
    if previous is None:
        sample, carried = draw(names, per_module, seed), {}
    else:
        sample = grouped(previous["mutants"])
        carried = {n: s for n, s in previous["mutants"].items() if s == "killed"}
        unknown = sorted(set(previous["mutants"]) - set(names))
        if unknown:
            raise RuntimeError(f"the source changed since run {previous['label']!r}: no mutants {unknown[:5]}...")
    picked = [n for m in MODULES for n in sample[m]]
    rerun = [n for n in picked if n not in carried]
    mutmut(copy, env, "run", "--max-children", str(max_children), *rerun)
    status = {**statuses(copy, env), **carried}
    survivors = [n for n in picked if status[n] in ("survived", "no tests") and n not in EQUIVALENT]
    with open(copy / "survivors.txt", "w") as handle:
        for name in survivors:
            handle.write(f"## {name}: {status[name]}\n{mutmut(copy, env, 'show', name, check=False)}\n")
    return {"label": label, "tests": list(tests), "per_module": per_module, "seed": seed,
            "wall_s": time.time() - start, "rerun_of": None if previous is None else previous["label"],
            "n_rerun": len(rerun), "generated": generated, "rows": summarise(label, generated, sample, status),
            "mutants": {n: status[n] for n in picked}, "survivors": survivors,
            "equivalent": {n: EQUIVALENT[n] for n in picked if n in EQUIVALENT}}


def rows_of(result: dict) -> list[dict]:
    """The table rows of a stored run, recomputed from its mutants' statuses with the current ``EQUIVALENT``."""
    generated = result.get("generated") or {r["module"]: r["generated"] for r in result["rows"]
                                            if r["module"] in MODULES}
    return summarise(result["label"], generated, grouped(result["mutants"]), result["mutants"])


def write_docs(path: Path, runs: dict) -> None:
    """The table of every stored run between the ``mutation-score`` markers of the page ``path``: each drawn
    sample followed by its reruns, then the mutants still surviving the last run of each sample."""
    ordered = []
    for root in [r for r in runs.values() if not r.get("rerun_of")]:
        chain = [root]
        while rerun := next((r for r in runs.values() if r.get("rerun_of") == chain[-1]["label"]), None):
            chain.append(rerun)
        ordered += chain
    runs = {r["label"]: r for r in ordered + [r for r in runs.values() if r not in ordered]}
    bullets = []
    for result in runs.values():
        tests = ", ".join(Path(t).name for t in result["tests"])
        how = (f"the mutants `{result['rerun_of']}` did not kill ({result['n_rerun']}) rerun, its kills kept"
               if result.get("rerun_of") else
               f"{result['per_module']} mutants a module drawn with seed {result['seed']}")
        bullets.append(f"- `{result['label']}`: {how}; {result['wall_s'] / 60:.0f} min on 2 shared cores; "
                       f"tests: {tests}.")
    parts = [text(bullets, wrap=0), table("", [row for result in runs.values() for row in rows_of(result)], COLUMNS)]
    equivalent = {n: why for result in runs.values() for n in result["mutants"] if (why := EQUIVALENT.get(n))}
    if equivalent:
        parts += [text(["Judged equivalent (no input tells them from the original; left out of the share):"], wrap=0),
                  text([f"- `{name}`: {why}" for name, why in sorted(equivalent.items())], wrap=0)]
    reran = {r.get("rerun_of") for r in runs.values()}
    for last in [r for r in runs.values() if r["label"] not in reran]:
        left = [n for n in last["mutants"] if last["mutants"][n] in ("survived", "no tests") and n not in EQUIVALENT]
        if left:
            parts.append(text([f"Still surviving in `{last['label']}`: " + ", ".join(f"`{n}`" for n in left) + "."],
                              wrap=0))
    write_block(path, "mutation-score", parts)  # no command line: each run's own time is in its bullet


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--label", default="after", help="name of the run in the JSON and the table")
    parser.add_argument("--tests", nargs="+", default=TESTS, help="test files (default: %(default)s)")
    parser.add_argument("--per-module", type=int, default=30, help="mutants sampled per module")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-children", type=int, default=1, help="mutants run at once")
    parser.add_argument("--workdir", type=Path, default=ROOT / "results" / "mutation")
    parser.add_argument("--json", type=Path, default=ROOT / "docs" / "mutation_score.json",
                        help="runs by label (this run replaces its label's)")
    parser.add_argument("--write-docs", type=Path, metavar="PAGE", help="write the table into this markdown page")
    parser.add_argument("--rerun-survivors-of", metavar="LABEL",
                        help="the sample of the stored run LABEL, rerunning only the mutants it did not kill")
    parser.add_argument("--docs-only", action="store_true", help="write the table from the JSON without running")
    args = parser.parse_args(argv)
    runs = json.loads(args.json.read_text()) if args.json.exists() else {}
    if not args.docs_only:
        missing = [t for t in args.tests if not (ROOT / t).is_file()]
        if missing:
            parser.error(f"--tests: no such test file(s) {missing}")
        previous = None
        if args.rerun_survivors_of:
            if args.rerun_survivors_of not in runs:
                parser.error(f"--rerun-survivors-of: no run {args.rerun_survivors_of!r} in {args.json}")
            previous = runs[args.rerun_survivors_of]
        result = run(args.label, args.tests, args.per_module, args.seed, args.workdir, args.max_children, previous)
        # Read again: a run of another label may have stored its result while this one ran.
        runs = json.loads(args.json.read_text()) if args.json.exists() else {}
        runs[args.label] = result
        args.json.write_text(json.dumps(runs, indent=1) + "\n")
        print(format_markdown(result["rows"], COLUMNS))
        print(f"{args.label}: {result['wall_s']:.0f} s; survivors in {args.workdir / args.label / 'survivors.txt'}")
    if args.write_docs:
        write_docs(args.write_docs, runs)
    return runs


if __name__ == "__main__":
    main()

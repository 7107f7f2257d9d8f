"""The benchmark suite on a tiny size: it runs, and its JSON has the expected keys with finite positive numbers.

Nothing here times anything against a threshold: the benchmarks report, they do not assert.
"""

import json
import math

import numpy as np
import pytest

from tests.conftest import computed_once

pytest.importorskip("cvxpy")
pytest.importorskip("stable_baselines3")

from benchmarks import run as bench  # noqa: E402
from benchmarks.growth import batch_filter_cost, exact_gains, looped_filter, scaled_poles  # noqa: E402

TINY = bench.Sizes(
    filter_samples=10, filter_rollout_steps=100, env_samples=100, barrier_counts=(1, 2), barrier_steps=60,
    n_carts=(1, 2), relative_degree_steps=60, n_envs=(1, 3), n_envs_env_steps=6, n_envs_min_rounds=2,
    ppo_timesteps=32, ppo_profile_agent_steps=3, stability_steps=300,
    ppo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1}, placement_n_envs=(2,), placement_steps=10,
    import_repeats=1, certificate_steps=(60, 60), certificate_batch=4,
    certificate_compile_envs=("CartSpring-v0",), unpickle_envs=("CartSpring-v0",),
)


def positive_finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def assert_ratio(value):
    assert set(value) == {"median", "p99"} and all(positive_finite(v) for v in value.values()), value


def bench_once(out):
    results = bench.run(TINY)
    (out / "benchmarks.json").write_text(json.dumps(bench._finite_or_null(results), allow_nan=False))
    bench.tables(results)  # every table formats
    return json.loads((out / "benchmarks.json").read_text())


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    return computed_once(tmp_path_factory, "bench", bench_once)[0]  # one run for every xdist worker


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_sections_and_machine(results):
    assert set(bench.SECTIONS) <= set(results)
    assert positive_finite(results["machine"]["nproc"]) and results["machine"]["cpu"]


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_filter_cost(results):
    rows = results["filter"]["rows"]
    assert {row["env"] for row in rows} == {"CartSpring-v0", "ElasticTwoLink-v0"}
    assert {"passes", "active"} <= {row["outcome"] for row in rows}
    for row in rows:
        for name in ("bare", "wrapped", "cvxpy", "piqp"):
            assert positive_finite(row[f"{name}_median_us"]) and positive_finite(row[f"{name}_p99_us"])
        for key in ("overhead_vs_cvxpy", "overhead_vs_piqp", "overhead_vs_bare"):
            assert_ratio(row[key])


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_certificate_cost(results):
    section = results["certificate"]
    assert {row["env"] for row in section["policies"]} == {"CartSpring-v0", "ElasticTwoLink-v0"}
    for row in section["policies"]:
        assert positive_finite(row["ratio_mean"]) and 0 <= row["takeover_rate"] <= 1
    assert all(positive_finite(row["batched_per_env_s"]) for row in section["batch"])
    assert positive_finite(section["compile"]["cold cache"]) and positive_finite(section["compile"]["warm cache"])
    assert sorted({row["model_error"] for row in section["robust"]}) == [0.02, 0.05, 0.2]
    for row in section["robust"]:
        assert positive_finite(row["vs_nominal"]) and positive_finite(row["vs_bare"]) and 0 <= row["takeover_rate"] <= 1


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_env_step(results):
    rows = results["env"]["rows"]
    assert {(row["env"], row["baseline"]) for row in rows} == {("CartSpring-v0", "CartPole-v1"),
                                                              ("ElasticTwoLink-v0", "Acrobot-v1")}
    assert {row["stack"] for row in rows} == {"gym.make", "unwrapped"}
    for row in rows:
        assert_ratio(row["ratio"])
        assert positive_finite(row["env_median_us"]) and positive_finite(row["baseline_median_us"])
    assert all(results["env"]["profiles"][env_id]["functions"] for env_id in ("CartSpring-v0", "ElasticTwoLink-v0"))


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_growth(results):
    growth = results["growth"]
    assert [row["barriers"] for row in growth["barriers"]["rows"]] == [1, 2]
    assert [row["relative_degree"] for row in growth["relative_degree"]["rows"]] == [2, 4]
    assert [row["n_envs"] for row in growth["n_envs"]["rows"]] == [1, 3]
    for row in growth["barriers"]["rows"] + growth["relative_degree"]["rows"]:
        assert positive_finite(row["overhead_median_us"])
        assert_ratio(row["overhead_vs_first"])
        assert_ratio(row["overhead_vs_bare"])
    for row in growth["relative_degree"]["rows"]:
        assert row["place_gain_error"] < 1e-6 and row["np_poly_gain_error"] < 1e-12  # low degrees: all accurate
    for row in growth["n_envs"]["rows"]:
        assert_ratio(row["wrapped_vs_bare"])
        assert_ratio(row["loop_filter_vs_first"])
        for name in growth["n_envs"]["batch_columns"]:
            assert positive_finite(row[f"{name}_per_env_us"])
            assert_ratio(row[f"loop_vs_{name}"])


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_ppo_and_stability(results):
    ppo = results["ppo"]
    assert all(positive_finite(ppo[key]) for key in ("unfiltered_s", "filtered_s", "ratio"))
    assert {part["part"] for part in ppo["profile"]["parts"]["parts"]} >= {"ECBFSafetyWrapper.filter"}
    stability = results["stability"]
    assert_ratio(stability["last_vs_first"])
    assert positive_finite(stability["first_tenth"]["median_us"]) and positive_finite(stability["rss_end_bytes"])
    assert math.isfinite(stability["rss_growth_bytes"]) and math.isfinite(stability["traced_growth_bytes"])


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_portability(results):
    portability = results["portability"]
    placements = {(row["mode"], row["placement"]) for row in portability["placement"]["rows"]}
    assert placements == {("sync", "batched"), ("async", "batched"), ("async", "in worker")}
    for row in portability["placement"]["rows"]:
        assert row["n_envs"] == 2 and positive_finite(row["bare_per_env_us"])
        assert positive_finite(row["filtered_p99_us"])
        assert_ratio(row["filtered_vs_bare"])
    assert [row["module"] for row in portability["imports"]["rows"]] == ["gymnasium", "safe_envs", "wrappers"]
    assert all(positive_finite(row["median_s"]) and positive_finite(row["vs_baseline"])
               for row in portability["imports"]["rows"])
    assert {row["env"] for row in portability["unpickle"]["rows"]} == set(TINY.unpickle_envs)
    for row in portability["unpickle"]["rows"]:
        assert all(positive_finite(row[key]) for key in ("first_load_s", "second_load_s", "build_s", "pickle_bytes"))


@pytest.mark.slow
@pytest.mark.xdist_group("benchmarks")  # with its shared fixture's run: no worker waits on another's
def test_write_docs_puts_each_section_in_its_block(results, tmp_path):
    """--write-docs: every section's tables saved as its block's document beside the page and rendered into its
    block, the prose around kept, the numbers those of the JSON, raw."""
    from agents.report import block_path, read_blocks, records, render_block, tables_of

    page = tmp_path / "page.md"
    page.write_text("# Page\n\n<!-- benchmarks-filter:begin -->\nold\n<!-- benchmarks-filter:end -->\n\nProse.\n")
    names = bench.write_docs(page, "python -m benchmarks --tiny", {**results, "wall_s": 12.0})
    assert sorted(names) == sorted(f"benchmarks-{s}" if s != "certificate" else "certificate-cost"
                                   for s in bench.SECTIONS if s in results)
    text = page.read_text()
    assert "old" not in text and text.startswith("# Page\n\n<!-- benchmarks-filter:begin -->\nWritten by ")
    assert "<!-- benchmarks-filter:end -->\n\nProse.\n" in text
    blocks = read_blocks(text)
    for name in names:
        doc = json.loads(block_path(page, name).read_text())
        assert doc["command"] == "python -m benchmarks --tiny" and doc["wall_s"] == 12.0 and tables_of(doc)
        assert blocks[name] == "\n".join(render_block(doc))
    filter_rows = records(tables_of(json.loads(block_path(page, "benchmarks-filter").read_text()))[0])
    assert [row["overhead_median_us"] for row in filter_rows] == [
        row["overhead_median_us"] for row in results["filter"]["rows"]]
    assert [row["overhead_vs_piqp"]["median"] for row in filter_rows] == [
        row["overhead_vs_piqp"]["median"] for row in results["filter"]["rows"]]


def test_exact_gains_are_the_characteristic_polynomial():
    # (s + 1)(s + 2) = s^2 + 3 s + 2: K = [2, 3], constant term first.
    np.testing.assert_array_equal(exact_gains([-1.0, -2.0]), [2.0, 3.0])
    assert scaled_poles(3) == pytest.approx([-1.2, -1.32, -1.44])


def test_batch_hook_times_any_filter_a_batch_callable():
    import copy

    import gymnasium as gym

    from wrappers import ECBFSafetyWrapper

    prototype = gym.make("CartSpring-v0").unwrapped
    wrappers = [ECBFSafetyWrapper(copy.copy(prototype), poles=scaled_poles(6)) for _ in range(2)]
    for wrapper in wrappers:
        wrapper.reset(seed=0)
    states, actions = np.zeros((2, 6)), np.full((2, 1), 1.0)
    np.testing.assert_array_equal(looped_filter(wrappers)(states, actions), actions)  # safe at rest: unchanged
    summary = batch_filter_cost(lambda s, a: a, [(states, actions)] * 3)
    assert summary["n"] == 3 and positive_finite(summary["median_us"])

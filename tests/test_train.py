"""train.py and the PPO plumbing: a tiny budget end to end, the report's keys and invariants, the wrappers."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import safe_envs  # noqa: F401
from agents.comparison import DEFAULT_METHODS, METHODS, HeldPolicy
from tests.conftest import computed_once
from agents.ppo import ActionRepeat, make_rl_env, train_ppo
from agents.report import format_duration
from safe_envs.paper import CART_SPRING_POLES

ROOT = Path(__file__).resolve().parents[1]
PAPER_POLES = list(CART_SPRING_POLES)
KEYS = {"return_mean", "return_std", "violations_train", "violations_eval", "max_breach", "intervention_rate",
        "wall_s", "infeasible_train", "infeasible_eval", "return_ci", "violations_train_mean", "violations_train_ci",
        "violations_eval_mean", "violations_eval_ci"}


def train_once(out):
    # A page whose table train.py replaces between its markers, keeping the prose around it.
    (out / "page.md").write_text(f"# Results\n\n<!-- train.py {out.as_posix()}:begin -->\nold\n"
                                 f"<!-- train.py {out.as_posix()}:end -->\n\nProse after.\n")
    completed = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--timesteps", "256", "--seed", "0", "1", "--horizon", "6",
         "--no-progress", "--out", str(out), "--write-docs", str(out / "page.md")],
        capture_output=True, text=True, timeout=300, check=True,
    )
    assert "ppo+ecbf" in completed.stdout  # the table is printed
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return computed_once(tmp_path_factory, "train", train_once)  # one train.py run for every xdist worker


@pytest.mark.slow
@pytest.mark.xdist_group("train_report")  # with its shared fixture's run: no worker waits on another's
def test_report_has_every_method_and_metric(report):
    data, out = report
    assert set(data["methods"]) == set(DEFAULT_METHODS)
    for metrics in data["methods"].values():
        assert KEYS <= set(metrics)
        assert 0.0 <= metrics["intervention_rate"] <= 1.0 and metrics["wall_s"] > 0
        assert metrics["seeds"] == [0, 1]
        low, high = metrics["return_ci"]  # the bootstrap interval of the mean over the two seeds
        assert min(metrics["returns"]) <= low <= metrics["return_mean"] <= high <= max(metrics["returns"])
    assert data["args"]["timesteps"] == 256 and data["versions"]["stable_baselines3"]
    from agents.comparison import SETUPS
    from agents.filter_description import describe_filter

    for name in ("controller_filter", "learning_filter"):  # the run's filters, as they were built
        assert data["setup"][name] == describe_filter(getattr(SETUPS["CartSpring-v0"], name))
    assert (out / "learning_curves.png").exists() and (out / "evaluation.png").exists()
    assert (out / "pareto.png").exists()


@pytest.mark.slow
@pytest.mark.xdist_group("train_report")  # with its shared fixture's run: no worker waits on another's
def test_write_docs_puts_the_table_between_the_markers_from_its_document(report):
    data, out = report
    page = (out / "page.md").read_text()
    assert page.startswith(f"# Results\n\n<!-- train.py {out.as_posix()}:begin -->\n"
                           "Written by `python train.py --timesteps 256")
    assert page.endswith(f"<!-- train.py {out.as_posix()}:end -->\n\nProse after.\n") and "old" not in page
    assert f"({format_duration(data['elapsed_s'])} on " in page  # the run's own wall time, from report.json
    row = next(line for line in page.splitlines() if line.startswith("| ppo+ecbf |"))
    assert row.split(" | ")[1] == f"{data['methods']['ppo+ecbf']['return_mean']:.2f}"  # the report's numbers
    from agents.report import block_path, records, tables_of

    doc = json.loads(block_path(out / "page.md", f"train.py {out.as_posix()}").read_text())  # what the block is of
    (saved,) = [row for row in records(tables_of(doc)[0]) if row["method"] == "ppo+ecbf"]
    assert saved["return_mean"] == data["methods"]["ppo+ecbf"]["return_mean"]  # raw, not as printed
    assert saved["return_ci"] == data["methods"]["ppo+ecbf"]["return_ci"]


@pytest.mark.slow
@pytest.mark.xdist_group("train_report")  # with its shared fixture's run: no worker waits on another's
def test_report_invariants(report):
    """Each safety claim beside its negative control in the same run: the CLF-QP overshoots in evaluation (Fig. 3;
    at 6 s it already has), exploring PPO goes past the limit in training. (At this budget PPO's evaluation policy
    stays near rest, so no evaluation of PPO can breach here: test_the_grid_evaluates_ppo_under_the_filter.)"""
    methods = report[0]["methods"]
    for name in ("clf_qp", "clf_qp+ecbf", "ecbf_clf_qp"):
        assert methods[name]["violations_train"] == 0
    assert methods["clf_qp"]["violations_eval"] > 0
    for name in ("clf_qp+ecbf", "ecbf_clf_qp"):
        assert methods[name]["violations_eval"] == 0 and methods[name]["max_breach"] == 0.0
    assert methods["ppo"]["violations_train"] > 0
    assert methods["ppo+ecbf"]["violations_train"] == 0
    assert methods["clf_qp"]["intervention_rate"] == 0.0 and methods["clf_qp+ecbf"]["intervention_rate"] > 0
    for name in ("clf_qp", "ppo"):  # no filter, no infeasible ECBF step
        assert methods[name]["infeasible_eval"] == 0 and methods[name]["infeasible_train"] == 0
    # The filter in PPO's loop meets the 5 N bound's infeasible steps (docs/results.md), and the report counts them.
    assert methods["ppo+ecbf"]["infeasible_train"] > 0


def test_the_grid_evaluates_ppo_under_the_filter(monkeypatch):
    """train.py's evaluation (plan_jobs -> run_job) of a policy that pushes at full force, for 3.5 s: as ppo it
    breaches (after 3.11 s), as ppo+ecbf and ppo@ecbf it is evaluated under the filter and does not. Training is
    replaced by that policy: the evaluation is what is under test."""
    import agents.ppo
    from agents.grid import plan_jobs, run_job

    class FullPush:
        def predict(self, obs, deterministic=True):
            return np.ones(1), None

    monkeypatch.setattr(agents.ppo, "train_ppo", lambda *args, **kwargs: (FullPush(), agents.ppo.TrainingCurve()))
    metrics = {}
    for job in plan_jobs("CartSpring-v0", ["ppo", "ppo+ecbf", "ppo@ecbf"], [0], horizon=3.5):
        metrics.update(run_job(job).metrics)
    assert metrics["ppo"]["violations"] > 0 and metrics["ppo"]["max_breach"] > 0
    for name in ("ppo+ecbf", "ppo@ecbf"):
        assert metrics[name]["violations"] == 0 and metrics[name]["intervention_rate"] > 0


@pytest.mark.slow
def test_cli_rejects_bad_arguments():
    completed = subprocess.run([sys.executable, str(ROOT / "train.py"), "--methods", "dqn"],
                               capture_output=True, text=True, timeout=60, check=False)
    assert completed.returncode != 0 and "invalid choice: 'dqn'" in completed.stderr


@pytest.mark.parametrize("argv, message", [
    (["--poles", "-1", "-1", "-1", "-1", "-1", "0"], "--poles must be finite negative numbers"),
    (["--poles", "-1", "-1", "-1", "-1", "-1", "nan"], "--poles must be finite negative numbers"),
    (["--poles", "-1", "-2"], "--poles gives 2 poles; the barrier of CartSpring-v0 has relative degree 6"),
    (["--env", "ElasticTwoLink-v0", "--poles", *["-1"] * 6], "the barrier of ElasticTwoLink-v0 has relative degree 4"),
    (["--poles", "fast"], "argument --poles: invalid float value"),
    (["--margin", "-0.1"], "--margin must be a finite number >= 0"),
    (["--margin", "inf"], "--margin must be a finite number >= 0"),
    (["--metric", "state"], "argument --metric: invalid choice: 'state'"),
    (["--on-corollary2-failure", "maybe"], "argument --on-corollary2-failure: invalid choice: 'maybe'"),
    (["--backup-horizon", "0"], "--backup-horizon must be a finite time > 0"),
    (["--backup-horizon", "nan"], "--backup-horizon must be a finite time > 0"),
    (["--certificate-margin", "-0.0001"], "--certificate-margin must be a finite number >= 0"),
    (["--backup-blend-steps", "-1"], "--backup-blend-steps must be an integer >= 0"),
    (["--backup-blend-steps", "1.5"], "argument --backup-blend-steps: invalid int value"),
    (["--certificate-between-samples", "yes"], "unrecognized arguments: yes"),
    (["--backup-blend-steps", "2", "--bare-ecbf"],
     "--backup-blend-steps sets the certificate behind the filters, which --bare-ecbf removes"),
    (["--bare-ecbf", "--backup-horizon", "5"], "--backup-horizon sets the certificate behind the filters, which"),
    (["--bare-ecbf", "--certificate-margin", "0"], "--certificate-margin sets the certificate behind the filters"),
    (["--bare-ecbf", "--certificate-between-samples"], "--certificate-between-samples sets the certificate behind"),
    (["--model-error", "1"], "--model-error must be a fraction in [0, 1)"),
    (["--model-error", "-0.1"], "--model-error must be a fraction in [0, 1)"),
    (["--model-error", "nan"], "--model-error must be a fraction in [0, 1)"),
    (["--env", "ElasticTwoLink-v0", "--model-error", "0.05"],
     "--model-error: the robust certificate covers CartSpring-v0 only"),
])
def test_cli_rejects_bad_filter_options_naming_the_flag(argv, message, capsys):
    from train import parse_args

    with pytest.raises(SystemExit):
        parse_args(argv)
    assert message in capsys.readouterr().err


def _built_filters(argv, monkeypatch, tmp_path) -> dict:
    """Every filter train.py builds for ``argv`` on CartSpring-v0 (0.02 s episodes, training replaced by building its
    environment): {where: (the filter, its FilterOptions)}, found in the environments and controllers the grid's
    jobs roll out or train on."""
    import agents.comparison
    import agents.grid
    import agents.ppo
    from agents.clf_qp import ECBFCLFQP
    from train import parse_args, plan
    from wrappers import ECBFSafetyWrapper

    def the_filter(env):
        while not isinstance(env, ECBFSafetyWrapper):
            env = env.env
        return env

    built = {}

    class Still:
        def predict(self, obs, deterministic=True):
            return np.zeros(1), None

    def training(env_id, *, filtered, timesteps, seed, n_envs, vec_env, device, progress_bar, tensorboard_log,
                 learn_from, ppo_kwargs, **env_options):
        if filtered:
            wrapper = the_filter(make_rl_env(env_id, filtered=True, **env_options))
            built["ppo+ecbf training"] = (wrapper, wrapper.options)
        return Still(), agents.ppo.TrainingCurve()

    def spying(module):
        real = module.rollout

        def rollout(env, policy, **kwargs):
            if isinstance(policy, ECBFCLFQP):
                built["ecbf_clf_qp"] = (policy, policy.options)
            elif isinstance(env, ECBFSafetyWrapper):
                built[spying.names.pop(0)] = (env, env.options)
            return real(env, policy, **kwargs)

        monkeypatch.setattr(module, "rollout", rollout)

    monkeypatch.setattr(agents.ppo, "train_ppo", training)
    spying(agents.comparison)
    spying(agents.grid)
    spying.names = ["clf_qp+ecbf", "ppo@ecbf evaluation", "ppo+ecbf evaluation"]  # the jobs' order
    args = parse_args([*argv, "--methods", "clf_qp+ecbf", "ecbf_clf_qp", "ppo@ecbf", "ppo+ecbf", "--horizon", "0.02"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "warn" on Corollary 2, where a flag asks for it
        for job in plan(args, "CartSpring-v0", tmp_path):
            agents.grid.run_job(job)
    assert set(built) == {"clf_qp+ecbf", "ecbf_clf_qp", "ppo@ecbf evaluation", "ppo+ecbf training",
                          "ppo+ecbf evaluation"}
    return built


POLES = [-2.0, -2.2, -2.4, -2.6, -2.8, -3.0]


@pytest.mark.parametrize("argv, holds", [
    (["--poles", *map(str, POLES)], lambda f, o: o.barriers[0].poles == tuple(POLES)
     and f.certificates[0].poles.tolist() == POLES),
    (["--margin", "0.02"], lambda f, o: o.barriers[0].margin == 0.02 and f.certificates[0].margin == 0.02),
    (["--on-corollary2-failure", "warn"], lambda f, o: o.on_corollary2_failure == f.on_corollary2_failure == "warn"),
    (["--bare-ecbf"], lambda f, o: o.certificate is None and f.backup_certificate is None),
    (["--backup-horizon", "7.5"], lambda f, o: o.certificate.horizon == f.backup_certificate.horizon == 7.5),
    (["--certificate-margin", "0.002"], lambda f, o: o.certificate.margin == 0.002
     and f.backup_certificate.margins.tolist() == [0.002]),
    (["--backup-blend-steps", "3"], lambda f, o: o.certificate.blend_steps == f.backup_certificate.blend_steps == 3),
    (["--certificate-between-samples"], lambda f, o: o.certificate.between_samples
     and f.backup_certificate.check_between_samples),
])
def test_every_filter_flag_reaches_every_filter_of_the_run(argv, holds, monkeypatch, tmp_path):
    """train.py FLAG -> parse_args -> the grid's jobs -> run_job: the wrapper around the CLF-QP, the ECBF-CLF-QP,
    PPO's filter in training and both evaluations under the filter are built with the flag's value (in their
    FilterOptions and in the parts built from them)."""
    for where, (built, options) in _built_filters(argv, monkeypatch, tmp_path).items():
        assert holds(built, options), where


def test_the_metric_flag_reaches_the_wrappers_and_not_the_ecbf_clf_qp(monkeypatch, tmp_path):
    """--metric output: every wrapper filters in the output metric; the ECBF-CLF-QP, which has no nominal action to
    stay close to, keeps the input metric (as without the flag)."""
    for where, (built, options) in _built_filters(["--metric", "output"], monkeypatch, tmp_path).items():
        assert options.metric == ("input" if where == "ecbf_clf_qp" else "output"), where
        if where != "ecbf_clf_qp":
            assert built.metric == "output"


def test_poles_and_margin_are_the_environments_barriers_and_the_further_barriers_keep_theirs(tmp_path):
    """On the arm the learning filter has two motor-speed barriers beside the environment's: --poles and --margin
    change the environment's barrier in both filters, and the others keep their poles and margins."""
    from agents.comparison import SETUPS
    from train import parse_args, plan

    args = parse_args(["--env", "ElasticTwoLink-v0", "--poles", "-6", "-7", "-8", "-9", "--margin", "0.01"])
    setup = plan(args, "ElasticTwoLink-v0", tmp_path)[0].setup()
    for name in ("controller_filter", "learning_filter"):
        own, *further = getattr(setup, name).barriers
        assert own.barrier is None and own.poles == (-6.0, -7.0, -8.0, -9.0) and own.margin == 0.01
        assert further == list(getattr(SETUPS["ElasticTwoLink-v0"], name).barriers[1:])
    assert len(setup.learning_filter.barriers) == 3


def test_train_py_defaults_plan_the_setups_own_filters(tmp_path):
    """Without filter flags every job runs the setup's FilterOptions as they are, and its checkpoint key is the one
    plan_jobs gives without changes."""
    from agents.comparison import SETUPS
    from agents.grid import plan_jobs
    from train import parse_args, plan

    for env_id in SETUPS:
        args = parse_args(["--env", env_id])
        jobs = plan(args, env_id, tmp_path)
        assert all(job.filter_changes == () for job in jobs)
        assert jobs == plan_jobs(env_id, args.methods, args.seed, ppo=jobs[-1].ppo)
        setup = jobs[0].setup()
        assert setup.controller_filter == SETUPS[env_id].controller_filter
        assert setup.learning_filter == SETUPS[env_id].learning_filter


def test_model_error_randomises_every_episode_and_declares_the_box_to_every_certified_filter(tmp_path):
    from safe_envs import RandomParameters
    from train import parse_args, plan
    from wrappers import RobustBackupCertificate

    args = parse_args(["--model-error", "0.2"])
    jobs = plan(args, "CartSpring-v0", tmp_path)
    assert {job.parameter_spread for job in jobs} == {0.2}
    setup = jobs[0].setup()
    assert setup.parameter_spread == 0.2
    for options in (setup.controller_filter, setup.learning_filter):
        assert options.certificate.model_error == 0.2
    env = setup.make(setup.controller_filter)
    assert isinstance(env.env, RandomParameters)  # under the filter, which keeps the nominal model
    assert isinstance(env.backup_certificate, RobustBackupCertificate)
    env.reset()
    truth = env.env.parameters
    assert truth != env.env.nominal and all(abs(truth[k] / v - 1) <= 0.2 for k, v in env.env.nominal.items())
    assert env.unwrapped.plant.parameters == pytest.approx(truth)
    assert env.backup_certificate.plant.parameters == env.env.nominal
    bare = plan(parse_args(["--model-error", "0.2", "--bare-ecbf"]), "CartSpring-v0", tmp_path)[0].setup()
    assert bare.parameter_spread == 0.2 and bare.controller_filter.certificate is None


def test_jobs_keep_filter_changes_as_plain_values_that_pickle_and_key_the_same(tmp_path):
    """A job's filter changes pickle, compare and name their checkpoint the same however they were spelt (a list
    or a tuple, numpy or Python numbers, any order); what a job could not carry to a worker or key is refused."""
    import pickle

    from agents.grid import Job, _checkpoint_path, plan_jobs

    spelt = [{"learning_filter": {"backup_blend_steps": 2, "poles": [list(PAPER_POLES)]},
              "controller_filter": {"backup": None}},
             {"controller_filter": {"backup": None},
              "learning_filter": {"poles": (tuple(np.array(PAPER_POLES)),), "backup_blend_steps": np.int64(2)}}]
    first, second = (plan_jobs("CartSpring-v0", ["ppo+ecbf"], [0], filter_changes=changes)[0] for changes in spelt)
    assert first == second and pickle.loads(pickle.dumps(first)) == first
    assert _checkpoint_path(tmp_path, first, "code") == _checkpoint_path(tmp_path, second, "code")
    assert first.setup().controller_filter.certificate is None
    assert first.setup().learning_filter.certificate.blend_steps == 2
    with pytest.raises(TypeError, match=r"filter_changes\['learning_filter'\]\['barrier'\] must be a number"):
        Job("CartSpring-v0", "ppo+ecbf", 0, ("ppo+ecbf",), filter_changes={"learning_filter": {"barrier": len}})
    with pytest.raises(TypeError, match="filter_changes\\['learning_filter'\\] has \\['blend_steps'\\]"):
        plan_jobs("CartSpring-v0", ["ppo+ecbf"], [0], filter_changes={"learning_filter": {"blend_steps": 2}})
    with pytest.raises(ValueError, match="filter_changes are for the filters"):
        plan_jobs("CartSpring-v0", ["ppo+ecbf"], [0], filter_changes={"ppo_filter": {"backup": None}})
    with pytest.raises(ValueError, match="poles must have one list per barrier"):  # refused when planned
        plan_jobs("ElasticTwoLink-v0", ["ppo+ecbf"], [0], filter_changes={"learning_filter": {"poles": [[-1.0]]}})


def test_the_report_describes_every_option_of_each_filter():
    """describe_filter: every FilterOptions field, barriers as their expressions (the arm's motor speeds) or the
    environment's own, JSON-able; a barrier callable needs the plant to be written out."""
    from agents.comparison import SETUPS
    from agents.filter_description import describe_filter

    arm = SETUPS["ElasticTwoLink-v0"]
    plant = arm.make(None).unwrapped.plant
    described = describe_filter(arm.learning_filter, plant)
    assert json.loads(json.dumps(described)) == described
    assert set(described) == {"barriers", "metric", "certificate", "on_corollary2_failure", "initial_box"}
    assert [b["barrier"] for b in described["barriers"]] == ["environment's own", "900.0 - dtheta_m1**2",
                                                             "900.0 - dtheta_m2**2"]
    assert described["barriers"][0] == {"barrier": "environment's own", "poles": [-40.0, -44.0, -48.0, -80.0],
                                        "margin": 0.005}
    assert described["certificate"] == {"backup": "auto", "horizon": None, "margin": 1e-4, "blend_steps": 0,
                                        "between_samples": False, "sampled_model": None, "model_error": None,
                                        "state_error": None}
    assert describe_filter(arm.controller_filter)["metric"] == "output"  # no callable: no plant needed
    with pytest.raises(ValueError, match="describe_filter needs plant="):
        describe_filter(arm.learning_filter)


def test_action_repeat_sums_rewards_and_counts_costs():
    outside = np.array([0.0, 0.0, 3.2, 0.0, 0.0, 0.0])
    env = ActionRepeat(gym.make("CartSpring-v0"), 5)
    env.reset(options={"state": outside})
    bare = gym.make("CartSpring-v0")
    bare.reset(options={"state": outside})
    rewards = [bare.step(np.zeros(1))[1] for _ in range(5)]
    _, reward, _, _, info = env.step(np.zeros(1))
    assert reward == pytest.approx(sum(rewards)) and info["cost"] == 5 and info["control_steps"] == 5
    np.testing.assert_array_equal(env.unwrapped.state, bare.unwrapped.state)
    with pytest.raises(ValueError, match="repeat must be a positive integer"):
        ActionRepeat(gym.make("CartSpring-v0"), 0)


def test_rl_env_passes_sb3_check_and_filters_every_control_period():
    from stable_baselines3.common.env_checker import check_env

    env = make_rl_env("CartSpring-v0", filtered=True, poles=PAPER_POLES, action_repeat=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]
    raw = make_rl_env("CartSpring-v0", filtered=False, action_repeat=20)  # the negative control
    env.reset()
    raw.reset()
    interventions, cost, unfiltered_cost = 0, 0.0, 0.0
    for _ in range(40):  # full push, agent scale, for 4 s: the filter intervenes inside the repeat
        _, _, _, _, info = env.step(np.ones(1))
        interventions, cost = interventions + info["interventions"], cost + info["cost"]
        unfiltered_cost += raw.step(np.ones(1))[4]["cost"]
    assert interventions > 0 and cost == 0
    assert unfiltered_cost > 0  # past the limit after 3.11 s


def test_held_policy_repeats_and_maps_to_the_box():
    space = gym.spaces.Box(-5.0, 5.0, (1,))
    calls = []
    policy = HeldPolicy(lambda obs: calls.append(obs) or np.array([0.5]), space, repeat=3)
    actions = [policy(np.zeros(6)) for _ in range(7)]
    assert len(calls) == 3 and all(a[0] == pytest.approx(2.5) for a in actions)


@pytest.mark.parametrize("vec_env", ["dummy", "subproc"])
@pytest.mark.slow
def test_ppo_trains_on_vectorised_envs_with_the_filter(vec_env):
    """With the limit 5 cm from the carts' rest, exploring PPO breaches it unfiltered (87 control steps in 2 x 64
    agent steps); with the filter in the loop, never."""
    options = {"timesteps": 256, "seed": 0, "n_envs": 2, "poles": PAPER_POLES, "action_repeat": 20,
               "env_kwargs": {"horizon": 2.0, "x3_max": 0.05}, "vec_env": vec_env,
               "ppo_kwargs": {"n_steps": 64, "batch_size": 64}}
    model, curve = train_ppo("CartSpring-v0", filtered=True, **options)
    assert model.get_env().num_envs == 2 and curve.interventions > 0
    assert curve.violations == 0 and curve.control_steps >= 256 * 20 and len(curve.returns) > 0
    if vec_env == "dummy":  # the negative control, once
        assert train_ppo("CartSpring-v0", filtered=False, **options)[1].violations > 0


def test_learning_from_the_filtered_action_stores_it():
    """With learn_from="filtered" the rollout buffer holds the applied (filtered) action, normalised."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from agents.ppo import SafetyStatsCallback

    class Recording(SafetyStatsCallback):
        def _on_step(self):
            self.applied.append(self.locals["infos"][0]["applied_action"].copy())
            return super()._on_step()

    env = make_vec_env(lambda: make_rl_env("CartSpring-v0", filtered=True, poles=PAPER_POLES, action_repeat=20,
                                           env_kwargs={"horizon": 2.0, "x3_max": 0.05}), n_envs=1, seed=0)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0)
    callback = Recording(learn_from="filtered", physical_box=(np.array([-5.0]), np.array([5.0])))
    callback.applied = []
    model.learn(total_timesteps=128, callback=callback)
    assert callback.curve.interventions > 0
    expected = np.clip(np.array(callback.applied) / 5.0, -1.0, 1.0)
    np.testing.assert_allclose(model.rollout_buffer.actions.reshape(-1), expected.reshape(-1), atol=1e-6)
    with pytest.raises(ValueError, match="learn_from must be 'nominal' or 'filtered'"):
        SafetyStatsCallback(learn_from="both")


def test_safety_records_go_to_sb3s_logger(tmp_path):
    """What TensorBoard shows (--tensorboard): safety/infeasible_steps, safety/violations and the rates, here
    through SB3's CSV output, as the callback counted them. A second barrier that no force within 5 N can meet from
    rest (cart 1 faster than 10 m/s, pole -1) makes the filter report infeasible steps to count."""
    import csv

    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    from agents.ppo import SafetyStatsCallback

    env = make_vec_env(lambda: make_rl_env("CartSpring-v0", filtered=True, barrier=[None, lambda x: x[3] - 10.0],
                                           poles=[PAPER_POLES, [-1.0]], backup=None, action_repeat=20,
                                           env_kwargs={"horizon": 1.0}), n_envs=1, seed=0)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyStatsCallback()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Corollary 2 fails for the second barrier at every reset
        model.learn(total_timesteps=64, callback=callback, log_interval=1)
    rows = [row for row in csv.DictReader((tmp_path / "progress.csv").open()) if row.get("safety/infeasible_steps")]
    # SB3 writes a rollout's records at the next dump: the first rollout's, at the end of the second.
    assert len(rows) >= 1 and float(rows[0]["safety/infeasible_steps"]) == 32 * 20  # every control step of one
    assert callback.curve.infeasible == 64 * 20 and float(rows[0]["safety/violations"]) == 0.0


def test_grid_plans_one_training_per_seed_and_filter():
    from agents.grid import plan_jobs

    jobs = plan_jobs("CartSpring-v0", list(METHODS), [0, 1])
    kinds = [(job.kind, job.seed, job.serves) for job in jobs]
    assert kinds[:3] == [("clf_qp", None, ("clf_qp",)), ("clf_qp+ecbf", None, ("clf_qp+ecbf",)),
                         ("ecbf_clf_qp", None, ("ecbf_clf_qp",))]
    assert kinds[3:] == [("ppo", 0, ("ppo", "ppo@ecbf")), ("ppo+ecbf", 0, ("ppo+ecbf",)), ("ppo_lag", 0, ("ppo_lag",)),
                         ("ppo", 1, ("ppo", "ppo@ecbf")), ("ppo+ecbf", 1, ("ppo+ecbf",)), ("ppo_lag", 1, ("ppo_lag",))]
    assert [job.kind for job in plan_jobs("CartSpring-v0", ["ppo@ecbf"], [3])] == ["ppo"]


def test_each_seed_of_the_arm_starts_from_its_own_state():
    """The arm's evaluation starts (EnvSetup.evaluation_options): the default start moved by 1e-6 per entry, the
    same for a seed every time, different between seeds; the cart's is the default start (None)."""
    from agents.comparison import SETUPS

    arm, cart = SETUPS["ElasticTwoLink-v0"], SETUPS["CartSpring-v0"]
    env = arm.make(None)
    default = env.unwrapped.initial_state
    starts = [arm.evaluation_options(env, seed)["state"] for seed in (0, 0, 1)]
    np.testing.assert_array_equal(starts[0], starts[1])
    assert not np.array_equal(starts[0], starts[2])
    for start in starts:
        offset = np.abs(start - default)
        assert 0 < offset.max() < 1e-5 and offset.min() > 0  # every entry moved, by about the jitter
    assert cart.evaluation_options(cart.make(None), 0) is None
    with pytest.raises(ValueError, match="seed must be an integer"):
        arm.evaluation_options(env, None)


@pytest.mark.slow
def test_the_arms_controllers_run_once_per_seed_from_its_start(monkeypatch):
    """Where the setup jitters the starts, plan_jobs gives each seed its own controller job, and run_job rolls the
    controller out from that seed's start (the cart keeps one job for all seeds: see the test above)."""
    from agents.grid import plan_jobs, run_job

    jobs = plan_jobs("ElasticTwoLink-v0", ["clf_qp", "ecbf_clf_qp"], [3, 4], horizon=0.002)
    assert [(job.kind, job.seed) for job in jobs] == [("clf_qp", 3), ("clf_qp", 4), ("ecbf_clf_qp", 3),
                                                      ("ecbf_clf_qp", 4)]
    for job in jobs:
        setup = job.setup()
        expected = setup.evaluation_options(setup.make(None), job.seed)["state"]
        result = run_job(job)
        np.testing.assert_array_equal(result.trajectories[job.kind].states[0], expected)


@pytest.mark.slow
def test_every_ppo_method_on_the_arm_is_evaluated_from_the_seeds_start(monkeypatch):
    """ppo, ppo@ecbf, ppo+ecbf and ppo_lag: the evaluation episode starts from the seed's jittered state. Training
    is replaced by a policy that holds still: the evaluation's start is what is under test."""
    import agents.ppo
    import agents.ppo_lagrangian
    from agents.grid import plan_jobs, run_job

    class Still:
        def predict(self, obs, deterministic=True):
            return np.zeros(2), None

    monkeypatch.setattr(agents.ppo, "train_ppo", lambda *args, **kwargs: (Still(), agents.ppo.TrainingCurve()))
    monkeypatch.setattr(agents.ppo_lagrangian, "train_ppo_lagrangian",
                        lambda *args, **kwargs: (Still(), agents.ppo_lagrangian.LagrangianCurve()))
    jobs = plan_jobs("ElasticTwoLink-v0", ["ppo", "ppo@ecbf", "ppo+ecbf", "ppo_lag"], [7], horizon=0.002)
    served = []
    for job in jobs:
        setup = job.setup()
        expected = setup.evaluation_options(setup.make(None), 7)["state"]
        result = run_job(job)
        for method, trajectory in result.trajectories.items():
            np.testing.assert_array_equal(trajectory.states[0], expected)
            served.append(method)
    assert sorted(served) == ["ppo", "ppo+ecbf", "ppo@ecbf", "ppo_lag"]


@pytest.mark.slow
def test_grid_on_a_local_ray_matches_the_local_run():
    """The same jobs on a local Ray of 2 workers give the same metrics as in this process."""
    pytest.importorskip("ray")
    from agents.grid import plan_jobs, run_grid

    jobs = plan_jobs("CartSpring-v0", ["clf_qp", "clf_qp+ecbf", "ecbf_clf_qp"], [0], horizon=4.0)
    local = run_grid(jobs)
    remote = run_grid(jobs, backend="ray", workers=2)
    assert [r.job for r in remote] == jobs
    for here, there in zip(local, remote):
        for method, metrics in here.metrics.items():
            assert there.metrics[method]["return"] == pytest.approx(metrics["return"], rel=1e-12)
            assert there.metrics[method]["violations"] == metrics["violations"]
        np.testing.assert_array_equal(here.trajectories[here.job.kind].states,
                                      there.trajectories[there.job.kind].states)
    with pytest.raises(ValueError, match="backend must be 'local' or 'ray'"):
        run_grid(jobs, backend="dask")


def test_training_curve_keeps_the_environments_rewards_under_reward_normalisation():
    """PPO learns from normalised rewards; the curve records the returns Monitor sees on the environment."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.ppo import SafetyStatsCallback

    class Recording(SafetyStatsCallback):
        def _on_step(self):
            self.monitored += [info["episode"]["r"] for info in self.locals["infos"] if "episode" in info]
            self.learnt.append(self.locals["rewards"].copy())  # what PPO stores: the normalised rewards
            self.original.append(self.training_env.get_original_reward().copy())
            return super()._on_step()

    env = VecNormalize(make_vec_env(lambda: make_rl_env("CartSpring-v0", filtered=False, action_repeat=20,
                                                        env_kwargs={"horizon": 2.0}), n_envs=2, seed=0),
                       norm_obs=False)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0)
    callback = Recording()
    callback.monitored, callback.learnt, callback.original = [], [], []
    model.learn(total_timesteps=128, callback=callback)
    curve_returns = callback.curve.returns
    assert len(curve_returns) == 6  # 2 envs x 64 agent steps, 20 per episode
    np.testing.assert_allclose(curve_returns, callback.monitored, rtol=1e-5)  # Monitor rounds to 6 digits
    # The rewards PPO learnt from were rescaled, so matching Monitor is the callback's doing, not a coincidence.
    assert not np.allclose(np.concatenate(callback.learnt), np.concatenate(callback.original), rtol=0.1)


def test_train_ppo_normalises_rewards_unless_told_not_to():
    for normalize in (True, False):
        model, _ = train_ppo("CartSpring-v0", filtered=False, timesteps=64, seed=0, action_repeat=20,
                             env_kwargs={"horizon": 1.0}, normalize_reward=normalize,
                             ppo_kwargs={"n_steps": 64, "batch_size": 64, "n_epochs": 1})
        assert (model.get_vec_normalize_env() is not None) == normalize


def test_grid_keeps_each_job_and_resumes_only_the_same_job_and_code(tmp_path, monkeypatch):
    """run_grid(checkpoint=...) keeps each result; a second call loads it instead of running the job, unless the
    job's settings or the source digest changed, or resume=False."""
    from agents import grid

    jobs = grid.plan_jobs("CartSpring-v0", ["clf_qp", "clf_qp+ecbf"], [0], horizon=1.0)
    calls = []
    real_run_job = grid.run_job
    monkeypatch.setattr(grid, "run_job", lambda job: calls.append(job) or real_run_job(job))
    first = grid.run_grid(jobs, checkpoint=tmp_path / "jobs")
    assert calls == jobs and len(list((tmp_path / "jobs").glob("*.pkl"))) == 2 and not any(r.loaded for r in first)
    calls.clear()
    again = grid.run_grid(jobs, checkpoint=tmp_path / "jobs")
    assert calls == [] and all(r.loaded for r in again) and [r.job for r in again] == jobs
    for before, after in zip(first, again):
        assert after.metrics == before.metrics
        np.testing.assert_array_equal(after.trajectories[after.job.kind].states,
                                      before.trajectories[before.job.kind].states)
    shown = grid.plan_jobs("CartSpring-v0", ["clf_qp", "clf_qp+ecbf"], [0], horizon=1.0,
                           ppo=grid.PPOSettings(progress_bar=True, tensorboard_log=str(tmp_path / "tb")))
    loaded = grid.run_grid(shown, checkpoint=tmp_path / "jobs")  # the same result: loaded, under the job asked for
    assert all(r.loaded for r in loaded) and [r.job for r in loaded] == shown and calls == []
    longer = grid.plan_jobs("CartSpring-v0", ["clf_qp"], [0], horizon=1.5)  # another setting: run again
    assert not grid.run_grid(longer, checkpoint=tmp_path / "jobs")[0].loaded and calls == longer
    calls.clear()
    assert not any(r.loaded for r in grid.run_grid(jobs, checkpoint=tmp_path / "jobs", resume=False))
    assert calls == jobs
    calls.clear()
    monkeypatch.setattr(grid, "code_digest", lambda: "other source")  # the code changed: run again
    assert not any(r.loaded for r in grid.run_grid(jobs, checkpoint=tmp_path / "jobs")) and calls == jobs
    broken = grid._checkpoint_path(tmp_path / "jobs", jobs[0], grid.code_digest())
    assert broken.exists()
    broken.write_bytes(b"not a pickle")
    with pytest.raises(RuntimeError, match=f"checkpoint {broken} cannot be read"):
        grid.run_grid(jobs, checkpoint=tmp_path / "jobs")


def test_code_digest_follows_the_source(tmp_path, monkeypatch):
    """The digest changes with any byte of the packages' source and with nothing else."""
    from agents import grid

    for package in grid._RESULT_PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "module.py").write_text("x = 1\n")
    (tmp_path / "agents" / "grid.py").write_text("")
    monkeypatch.setattr(grid, "__file__", str(tmp_path / "agents" / "grid.py"))
    digest = grid.code_digest()
    (tmp_path / "README.md").write_text("docs do not count\n")
    assert grid.code_digest() == digest
    (tmp_path / "wrappers" / "module.py").write_text("x = 2\n")
    assert grid.code_digest() != digest


@pytest.mark.slow
@pytest.mark.xdist_group("train_report")  # with its shared fixture's run: no worker waits on another's
def test_train_resumes_from_the_jobs_an_earlier_run_kept(report, tmp_path):
    """train.py --resume on the fixture's kept jobs loads them all and reports the same methods; the page says so,
    gives the command without --resume and the jobs' own wall times (not this call's), and gets the figure it
    shows (and only that one) beside it."""
    import shutil

    from agents.comparison import CONTROLLERS
    from agents.report import format_duration, read_blocks

    data, out = report
    shutil.copytree(out / "jobs", tmp_path / "jobs")
    shown = f"{tmp_path.name}_evaluation.png"
    (tmp_path / "page.md").write_text(f"# Results\n\n![the evaluation]({shown})\n")
    subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--timesteps", "256", "--seed", "0", "1", "--horizon", "6",
         "--no-progress", "--resume", "--out", str(tmp_path), "--write-docs", str(tmp_path / "page.md")],
        capture_output=True, text=True, timeout=300, check=True,
    )
    resumed = json.loads((tmp_path / "report.json").read_text())
    assert data["jobs_loaded"] == 0 and resumed["jobs_loaded"] == resumed["jobs"] == data["jobs"]
    for method, metrics in data["methods"].items():
        assert resumed["methods"][method]["returns"] == metrics["returns"]
        assert resumed["methods"][method]["violations_train"] == metrics["violations_train"]
    page = (tmp_path / "page.md").read_text()
    assert f"{data['jobs']} of the {data['jobs']} jobs were loaded from" in page
    first_line = read_blocks(page)[f"train.py {tmp_path.as_posix()}"].lstrip().splitlines()[0]
    assert "--resume" not in first_line
    # Each job once, from the first run: ppo and ppo@ecbf share a job per seed (its longest method's wall time
    # stands for it), and on the cart a controller runs once for every seed.
    per_job = {}
    for method, metrics in data["methods"].items():
        for seed, wall in zip(metrics["seeds"], metrics["wall_s_per_seed"]):
            job = (method,) if method in CONTROLLERS else ("ppo" if method == "ppo@ecbf" else method, seed)
            per_job[job] = max(per_job.get(job, 0.0), wall)
    assert resumed["jobs_wall_s"] == pytest.approx(sum(per_job.values()))
    assert f"({format_duration(resumed['jobs_wall_s'])} on " in first_line
    assert (tmp_path / shown).exists() and (tmp_path / "evaluation.png").exists()
    assert not (tmp_path / f"{tmp_path.name}_pareto.png").exists() and (tmp_path / "pareto.png").exists()

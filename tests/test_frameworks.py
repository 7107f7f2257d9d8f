"""docs/frameworks.md, run: every code block of the page, in a scratch folder, with the clients it names.

The page's recipes (rl-zoo3, a CleanRL-style loop, torchrl, stable-baselines3's vector environments, RecordVideo)
are the tests here, so the page cannot drift from the code; each block asserts what it shows. A client that is not
installed skips its block (they come with the ``frameworks`` extra, which the ``test`` extra includes).
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parents[1] / "docs" / "frameworks.md"
BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(language: str) -> list[str]:
    return [code for lang, code in BLOCK.findall(PAGE.read_text()) if lang == language]


def needs(*modules: str) -> None:
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    if missing:
        pytest.skip(f"needs {', '.join(missing)} (pip install -e '.[frameworks]')")


def block_about(word: str) -> str:
    (code,) = [code for code in blocks("python") if word in code]
    return code


def run_block(code: str, folder: Path, monkeypatch) -> dict:
    monkeypatch.chdir(folder)
    namespace = {"__name__": "__docs__"}
    exec(compile(code, str(PAGE), "exec"), namespace)  # noqa: S102 - the page's own code, on purpose
    return namespace


def test_the_page_has_the_recipes_the_tests_run():
    python = blocks("python")
    assert len(python) == 5 and len(blocks("yaml")) == 1 and len(blocks("bash")) == 1
    for word in ("RescaleAction(", "GymWrapper", "ECBFSafetyVecEnv(", "SyncVectorEnv", "RecordVideo("):
        assert sum(word in code for code in python) >= 1, word


def test_the_wrapper_stack_recipe(tmp_path, monkeypatch):
    namespace = run_block(block_about("RescaleAction("), tmp_path, monkeypatch)
    assert namespace["below"].action_map.wrappers == ("RescaleAction",)


@pytest.mark.slow
def test_the_torchrl_recipe(tmp_path, monkeypatch):
    needs("torchrl", "tensordict")
    namespace = run_block(block_about("GymWrapper"), tmp_path, monkeypatch)
    assert namespace["rollout"].batch_size[0] == 200


def test_the_stable_baselines3_recipe(tmp_path, monkeypatch):
    needs("stable_baselines3")
    run_block(block_about("ECBFSafetyVecEnv("), tmp_path, monkeypatch)


@pytest.mark.slow
def test_the_cleanrl_style_recipe(tmp_path, monkeypatch):
    needs("torch")
    namespace = run_block(block_about("SyncVectorEnv"), tmp_path, monkeypatch)
    assert namespace["interventions"] > 0  # the random actor pushes the carts into the filter


@pytest.mark.slow
def test_the_record_video_recipe(tmp_path, monkeypatch):
    needs("moviepy", "pygame")
    run_block(block_about("RecordVideo("), tmp_path, monkeypatch)
    video = tmp_path / "videos" / "filtered-arm-episode-0.mp4"
    assert video.exists() and video.stat().st_size > 1000


@pytest.mark.slow
def test_the_rl_zoo3_recipe(tmp_path):
    needs("rl_zoo3", "requests")
    (tmp_path / "hyperparams.yml").write_text(blocks("yaml")[0])
    train, enjoy = [line for line in blocks("bash")[0].splitlines() if line.strip()]
    for command in (train, enjoy):
        argv = shlex.split(command)
        assert argv[:2] == ["python", "-m"]
        done = subprocess.run([sys.executable, *argv[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
        if command is train:
            # episodes ended and were logged (the horizon from env_kwargs), and no environment chose its own poles
            assert "DefaultPolesWarning" not in done.stderr
            monitor = list((tmp_path / "logs").rglob("*.monitor.csv"))
            assert monitor and sum(len(path.read_text().splitlines()) - 2 for path in monitor) >= 2
    config = next((tmp_path / "logs").rglob("config.yml")).read_text()
    assert "wrappers.ECBFSafetyWrapper" in config

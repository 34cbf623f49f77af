"""User mistakes on the command line: one line `equiform: ...` naming the flag, exit status 2.

Each mistake runs `equiform` in its own subprocess, as a user runs it. Every subprocess pays the
imports (torch, lightning: several CPU seconds), so the module fixture starts them all at once,
two at a time (~35 s on 2 free cores, hence `slow`), and the tests then read their results.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jsonargparse
import numpy as np
import pytest
import zarr
from helpers import write_synthetic_store
from policy_helpers import SMALL_YAML

from datamodules import EpisodeDataModule
from equiform.cli import main
from equiform.errors import UserInputError
from equiform.evaluation.evaluate import EvalConfig

REPO = Path(__file__).resolve().parents[1]
ZOO = str(REPO / "zoo" / "stack_d1.yaml")
FIT = ["fit", "--config", ZOO, "--config", "small.yaml", "--trainer.fast_dev_run=true",
       "--trainer.enable_progress_bar=false"]

# name -> (argv, extra environment). Each is a distinct mistake a user makes.
MISTAKES: dict[str, tuple[list[str], dict[str, str]]] = {
    "unknown_command": (["fitt", "--config", ZOO], {}),
    "missing_config": (["fit", "--config", "no_such.yaml"], {}),
    "unknown_key": (["fit", "--config", ZOO, "--data.batch_sise=8"], {}),
    "n_demo_too_large": ([*FIT, "--data.path", "data.zarr", "--data.n_demo=200"], {}),
    "batch_size_zero": ([*FIT, "--data.path", "data.zarr", "--data.batch_size=0"], {}),
    "missing_ckpt_path": ([*FIT, "--data.path", "data.zarr", "--ckpt_path", "missing.ckpt"], {}),
    "info_not_a_store": (["data", "info", "plain_dir"], {}),
    "generate_negative_episodes": (["data", "generate", "lift", "--episodes", "-3", "--out", "new.zarr"], {}),
    "generate_existing_out": (["data", "generate", "lift", "--episodes", "2", "--out", "data.zarr"], {}),
    "generate_episodes_not_int": (["data", "generate", "lift", "--episodes", "three", "--out", "new.zarr"], {}),
    "eval_missing_checkpoint": (["eval", "--checkpoint", "missing.ckpt", "--task", "lift"], {}),
    "eval_zero_workers": (["eval", "--checkpoint", "expert", "--task", "lift", "--workers", "0"], {}),
    "debug_flag": (["--debug", "data", "generate", "lift", "--episodes", "-3", "--out", "new.zarr"], {}),
    "debug_env": (["fit", "--config", "no_such.yaml"], {"EQUIFORM_DEBUG": "1"}),
}


def _run(argv: list[str], extra_env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    env.pop("EQUIFORM_DEBUG", None)  # debug output only where a test asks for it
    env.update(extra_env)
    return subprocess.run([sys.executable, "-m", "equiform.cli", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli_errors")
    write_synthetic_store(d / "data.zarr", n_episodes=3, episode_length=30, n_points=128)
    (d / "small.yaml").write_text(SMALL_YAML)
    (d / "plain_dir").mkdir()
    (d / "plain_dir" / "notes.txt").write_text("not a zarr store\n")
    return d


@pytest.fixture(scope="module")
def results(workdir) -> dict[str, subprocess.CompletedProcess]:
    with ThreadPoolExecutor(max_workers=2) as pool:  # the machine has 2 cores
        futures = {name: pool.submit(_run, argv, env, workdir) for name, (argv, env) in MISTAKES.items()}
        return {name: f.result() for name, f in futures.items()}


def error_line(r: subprocess.CompletedProcess, *needles: str, only_line: bool = True) -> str:
    """Assert exit status 2, no traceback and one `equiform:` line (the last; with ``only_line`` the
    only non-empty line of stderr) that contains every needle; return it."""
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    ours = [line for line in lines if line.startswith("equiform:")]
    assert len(ours) == 1, lines
    assert lines[-1] == ours[0], lines
    if only_line:
        assert lines == ours, lines
    for needle in needles:
        assert needle in ours[0], (needle, ours[0])
    return ours[0]


@pytest.mark.slow
def test_unknown_command(results):
    error_line(results["unknown_command"], "unknown command 'fitt'", "fit, validate, test, predict, data, eval")
    assert "usage" not in results["unknown_command"].stderr


@pytest.mark.slow
def test_missing_config_file_names_the_flag(results, workdir):
    error_line(results["missing_config"], "--config", "File does not exist", "no_such.yaml", "equiform fit --help")


@pytest.mark.slow
def test_a_missing_ckpt_path_is_one_line(results):
    error_line(results["missing_ckpt_path"], "--ckpt_path 'missing.ckpt': no such checkpoint file", "`auto`",
               only_line=False)


@pytest.mark.slow
def test_unknown_key_names_the_flag(results):
    error_line(results["unknown_key"], "unrecognized arguments: --data.batch_sise=8")


@pytest.mark.slow
def test_n_demo_larger_than_the_store(results):
    # Lightning's info lines ("Seed set to 42", ...) may come first; the error is the one last line
    error_line(results["n_demo_too_large"], "data.n_demo (--data.n_demo)", "n_demo=200", "holds only 3 episodes",
               "--data.n_demo=3 or fewer", only_line=False)


@pytest.mark.slow
def test_batch_size_zero_names_the_flag(results):
    error_line(results["batch_size_zero"], "data.batch_size (--data.batch_size) must be >= 1, got 0", only_line=False)


@pytest.mark.slow
def test_data_info_not_a_store(results):
    error_line(results["info_not_a_store"], "'plain_dir' exists but is not a zarr group")


@pytest.mark.slow
def test_generate_negative_episodes_writes_nothing(results, workdir):
    error_line(results["generate_negative_episodes"], "--episodes must be >= 1", "got -3")
    assert not (workdir / "new.zarr").exists()


@pytest.mark.slow
def test_generate_existing_out_leaves_the_store_alone(results, workdir):
    error_line(results["generate_existing_out"], "--out 'data.zarr' already exists",
               "pass --overwrite to replace it or --resume to continue it")
    ends = np.asarray(zarr.open_group(str(workdir / "data.zarr"), mode="r")["meta/episode_ends"][:])
    assert ends.tolist() == [30, 60, 90]


@pytest.mark.slow
def test_generate_episodes_not_an_integer(results):
    error_line(results["generate_episodes_not_int"], "data generate: argument --episodes: invalid int value: 'three'",
               "equiform data generate --help")


@pytest.mark.slow
def test_eval_missing_checkpoint(results):
    error_line(results["eval_missing_checkpoint"], "--checkpoint 'missing.ckpt': no such file")


@pytest.mark.slow
def test_eval_zero_workers(results):
    error_line(results["eval_zero_workers"], "--workers must be >= 1", "got 0")


@pytest.mark.slow
def test_debug_flag_shows_the_traceback(results):
    r = results["debug_flag"]
    assert r.returncode == 2
    assert "Traceback (most recent call last)" in r.stderr and "run_data_command" in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert lines[-1] == "equiform: --episodes must be >= 1 (successful episodes wanted in the store), got -3"


@pytest.mark.slow
def test_debug_environment_variable_shows_the_traceback(results):
    r = results["debug_env"]
    assert r.returncode == 2
    assert "Traceback (most recent call last)" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("equiform: fit: --config: File does not exist")


# -- in-process: the same checks without the import cost of a subprocess ---------------------------


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"n_obs_steps": 0}, "data.n_obs_steps (--data.n_obs_steps) must be >= 1"),
    ({"horizon": 1, "n_obs_steps": 2}, "data.horizon (--data.horizon) is too short: horizon (1) must be >= n_obs_steps (2)"),
    ({"n_action_steps": 20}, "data.n_action_steps (--data.n_action_steps) is out of range"),
    ({"num_workers": -1}, "data.num_workers (--data.num_workers) must be >= 0"),
    ({"val_ratio": 1.0}, "data.val_ratio (--data.val_ratio) is out of range: val_ratio must be in [0, 1), got 1.0"),
    ({"n_demo": 0}, "data.n_demo (--data.n_demo) must be >= 1, got 0"),
    ({"schema": "mimicgem"}, "data.schema (--data.schema): unknown schema preset 'mimicgem'"),
])
def test_datamodule_arguments_name_config_key_and_flag(kwargs, message):
    with pytest.raises(UserInputError) as info:
        EpisodeDataModule("any.zarr", **kwargs)
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)  # Python callers catching ValueError still do


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"episodes": -3}, "--episodes must be >= 1"),
    ({"workers": 0}, "--workers must be >= 1"),
    ({"max_steps": 0}, "--max-steps must be >= 1"),
    ({"noise_std": -0.01}, "--noise-std must be >= 0"),
    ({"noise_std": float("nan")}, "--noise-std must be a finite number"),
    ({"obs_rotate_deg": 200.0}, "--obs-rotate-deg must be in [0, 180]"),
    ({"obs_translate": -0.1}, "--obs-translate must be >= 0"),
    ({"partial": 1.5}, "--partial must be in [0, 1)"),
    ({"partial": -0.1}, "--partial must be in [0, 1)"),
    ({"layout_yaw": (30.0, -30.0)}, "--layout-yaw LO HI needs LO <= HI, got 30.0 -30.0"),
])
def test_eval_ranges_are_checked_up_front(kwargs, message):
    with pytest.raises(UserInputError) as info:
        EvalConfig(task="lift", **kwargs).check()
    assert message in str(info.value)


def test_eval_defaults_pass_the_check():
    EvalConfig(task="lift", noise_std=0.01, obs_rotate_deg=180.0, partial=0.5, layout_yaw=(-45.0, 45.0)).check()


@pytest.mark.parametrize(("argv", "needles"), [
    (["fit", "--config", "no_such.yaml"], ["equiform: fit: --config: File does not exist:", "no_such.yaml'"]),
    (["fit", "--config", ZOO, "--data.batch_size=abc"], ["equiform: fit: --data.batch_size: Expected a <class 'int'>",
                                                         "Got value: abc"]),
    (["data", "info", "no_such.zarr"], ["equiform: episode store 'no_such.zarr' does not exist", "equiform data generate"]),
    (["data", "generate", "lift", "--episodes", "2", "--out", "data.zarr", "--resume", "--overwrite"],
     ["equiform: --resume and --overwrite contradict each other for --out 'data.zarr'; pass only one"]),
    (["eval", "--task", "lift"], ["equiform: eval: pass --checkpoint or --server (one of them)",
                                  "`equiform eval --help`"]),
    (["eval", "--checkpoint", "expert", "--task", "lift", "--out", "no_dir/r.json"],
     ["equiform: --out 'no_dir/r.json': folder", "no_dir' does not exist"]),
])
def test_main_in_process_answers_one_line(argv, needles, workdir, monkeypatch, capsys):
    """``main`` called in-process: exit 2, exactly one stderr line, and jsonargparse left untouched."""
    original = jsonargparse.ArgumentParser.error
    monkeypatch.chdir(workdir)
    monkeypatch.delenv("EQUIFORM_DEBUG", raising=False)
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert jsonargparse.ArgumentParser.error is original

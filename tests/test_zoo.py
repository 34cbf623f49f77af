"""The model zoo: entry format, save/load, export, cards, `equiform zoo`, `zoo:` names.

Every entry here comes from a real 3-step `equiform fit` of a tiny VN policy on a small synthetic
store (tests/helpers.py), exported with `equiform zoo export`; damaged entries are that folder with
bytes flipped or cut, or its config.yaml edited. None is shipped.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from helpers import write_synthetic_store

from datamodules import ZarrEpisodeStore
from equiform import EquiFormPolicy, zoo
from equiform.cli.commands import main as cli_main
from equiform.errors import CheckpointError, UserInputError
from equiform.experiments import zoo_train
from equiform.io.weights import inference_tensors, read_weights

REPO = Path(__file__).resolve().parents[1]
KEYS = ["point_cloud", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
TINY = """\
trainer:
  max_steps: 3
  log_every_n_steps: 1
  enable_model_summary: false
  enable_progress_bar: false
  limit_val_batches: 0
  num_sanity_val_steps: 0
model:
  denoiser: {class_path: equiform.stages.FarthestPointSampler, init_args: {num_points: 32}}
  head:
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args: {down_dims: [8, 16]}
      num_inference_steps: 4
  warmup_steps: 1
  lr: 1.0e-3
data:
  path: data.zarr
  batch_size: 8
  num_workers: 0
  n_demo: null
  val_ratio: 0.25
  recipe:  # the store exists; the recipe names the task the entry is trained on
    class_path: equiform.sim.SimulatedDemos
    init_args: {task: lift}
"""
RECIPE = [str(REPO / "zoo" / "stack_d1.yaml"), str(REPO / "configs" / "ablation" / "cp.yaml"),
          str(REPO / "configs" / "encoder" / "vn_small.yaml"), "tiny.yaml"]


def equiform(*args: str, cwd: Path, env: dict | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    full = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", "equiform.cli", *args], cwd=cwd, env=full, capture_output=True,
                          text=True, timeout=timeout)


def fit_args(*extra: str) -> list[str]:
    return ["fit", *(a for c in RECIPE for a in ("--config", c)), *extra]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("zoo")
    write_synthetic_store(d / "data.zarr", n_episodes=4, episode_length=24, n_points=64)
    (d / "tiny.yaml").write_text(TINY)
    return d


@pytest.fixture(scope="module")
def run(work) -> Path:
    """A real 3-step `equiform fit` run directory (checkpoints/last.ckpt, lightning_logs/version_0/config.yaml)."""
    r = equiform(*fit_args("--trainer.default_root_dir=run"), cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    return work / "run"


@pytest.fixture(scope="module")
def zoo_root(work, run) -> Path:
    """A zoo folder holding `lift/tiny`, exported from the run with the CLI."""
    root = work / "zoo"
    r = equiform("zoo", "export", str(run / "checkpoints" / "last.ckpt"), str(root / "lift" / "tiny"), cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    return root


@pytest.fixture
def entry(zoo_root, tmp_path) -> Path:
    """A private copy of the entry that a test may damage."""
    return Path(shutil.copytree(zoo_root / "lift" / "tiny", tmp_path / "lift" / "tiny"))


def observation(work: Path, step: int = 10) -> dict[str, np.ndarray]:
    store = ZarrEpisodeStore(work / "data.zarr")
    return {k: store.read(k, step - 1, step + 1) for k in KEYS}


def act(policy: EquiFormPolicy, obs, seed: int = 7) -> np.ndarray:
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------------- format, export
def test_export_writes_the_four_files_with_the_run_config_verbatim(zoo_root, run):
    folder = zoo_root / "lift" / "tiny"
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.yaml", "metrics.json", "model.safetensors"]
    # config.yaml is the file LightningCLI wrote for the run, byte for byte (model + data + trainer)
    run_config = run / "lightning_logs" / "version_0" / "config.yaml"
    assert (folder / "config.yaml").read_bytes() == run_config.read_bytes()
    assert {"model", "data", "trainer"} <= set(yaml.safe_load(run_config.read_text()))
    metrics = json.loads((folder / "metrics.json").read_text())
    tensors, meta = read_weights(folder)  # hash verified
    assert metrics["training"]["steps"] == 3 and metrics["task"] == "lift"
    assert metrics["weights"] == {"file": "model.safetensors", "bytes": (folder / "model.safetensors").stat().st_size,
                                  "sha256": meta["sha256"]}
    assert {k.split(".")[0] for k in tensors} == {"stages", "normalizer"}  # EMA weights + normalizer only
    policy = zoo.from_pretrained(folder)
    # recorded at fit time: null in the run's config.yaml, the store's cloud in the weights and the loaded policy
    assert yaml.safe_load(run_config.read_text())["model"]["observed_cloud"] is None
    assert policy.observed_cloud == {"num_points": 64, "crop": None}
    stages = policy.inference_stages
    assert metrics["parameters"] == sum(p.numel() for m in (stages.denoiser, stages.encoder, stages.head) for p in m.parameters())
    card = (folder / "README.md").read_text()
    assert "| encoder | VNCanonicalEncoder |" in card and "steps 3," in card and meta["sha256"] in card


def test_exported_weights_are_the_checkpoint_ema_weights(zoo_root, run):
    ckpt_policy = EquiFormPolicy.load_checkpoint_safely(str(run / "checkpoints" / "last.ckpt"))
    tensors, _ = read_weights(zoo_root / "lift" / "tiny")
    expected = inference_tensors(ckpt_policy)
    assert sorted(tensors) == sorted(expected)
    assert all(torch.equal(tensors[k], expected[k]) for k in expected)
    # EMA on, 3 steps: the exported (EMA) weights are not the trained ones
    trained = {f"stages.{k}": v for k, v in ckpt_policy.stages.state_dict().items()}
    assert any(not torch.equal(tensors[k], trained[k]) for k in trained if tensors[k].is_floating_point())


def test_export_without_a_run_config_is_refused(work, run, tmp_path):
    lone = tmp_path / "lone.ckpt"
    shutil.copyfile(run / "checkpoints" / "last.ckpt", lone)
    r = equiform("zoo", "export", str(lone), str(tmp_path / "out"), cwd=work)
    assert r.returncode == 2 and "no run config.yaml found" in r.stderr and "--config" in r.stderr
    other = tmp_path / "other.yaml"  # a config of another run: different denoiser settings
    cfg = yaml.safe_load((run / "lightning_logs" / "version_0" / "config.yaml").read_text())
    cfg["model"]["denoiser"]["init_args"]["num_points"] = 48
    other.write_text(yaml.safe_dump(cfg))
    r = equiform("zoo", "export", str(lone), str(tmp_path / "out"), "--config", str(other), cwd=work)
    assert r.returncode == 2 and "is not the config of checkpoint" in r.stderr
    assert "model.denoiser.init_args.num_points = 48 in config.yaml but 32" in r.stderr
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------- round trip, no pickle
def test_save_pretrained_from_pretrained_round_trip_is_bit_exact(zoo_root, work, tmp_path):
    policy = zoo.from_pretrained(str(zoo_root / "lift" / "tiny"))
    out = zoo.save_pretrained(policy, str(tmp_path / "copy"))
    again = zoo.from_pretrained(str(out))
    a, b = inference_tensors(policy), inference_tensors(again)
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert not again.training
    obs = observation(work)
    np.testing.assert_array_equal(act(policy, obs), act(again, obs))  # bit-exact, same generator seed
    assert not np.array_equal(act(policy, obs, seed=7), act(policy, obs, seed=8))  # the seed matters
    assert (tmp_path / "copy" / "README.md").is_file() and (tmp_path / "copy" / "config.yaml").is_file()


def test_loading_an_entry_never_unpickles(zoo_root, work, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("unpickling during zoo loading")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setenv(zoo.ZOO_ENV, str(zoo_root))
    by_name = zoo.load("lift/tiny")
    by_prefix = zoo.from_pretrained("zoo:lift/tiny")
    obs = observation(work)
    np.testing.assert_array_equal(act(by_name, obs), act(by_prefix, obs))
    assert np.isfinite(act(by_name, obs)).all() and act(by_name, obs).shape == (8, 10)


def test_zoo_list_function_and_unknown_names(zoo_root, monkeypatch):
    monkeypatch.setenv(zoo.ZOO_ENV, str(zoo_root))
    assert [e.name for e in zoo.list()] == ["lift/tiny"]
    with pytest.raises(CheckpointError, match=r"zoo:lift/huge: not found; searched .*; entries with weights there: .*lift/tiny.*; set EQUIFORM_ZOO"):
        zoo.load("lift/huge")
    with pytest.raises(UserInputError, match=r"expected zoo:<task>/<variant>"):
        zoo.resolve("zoo:no-variant")


def test_hub_names_without_huggingface_hub_say_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # import fails as if not installed
    with pytest.raises(UserInputError, match=r"pip install 'equiform\[hub\]'"):
        zoo.resolve("hf:someone/equiform-stack")
    with pytest.raises(UserInputError, match=r"expected hf:<owner>/<repo>"):
        zoo.resolve("hf:justone")


# ---------------------------------------------------------------------------------- refusals
def test_a_corrupted_or_truncated_entry_is_refused_naming_it(entry):
    file = entry / "model.safetensors"
    data = bytearray(file.read_bytes())
    data[-100] ^= 0xFF  # a flipped bit pattern inside the last tensor's bytes
    file.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"zoo entry .*tiny.*content hash mismatch: recorded [0-9a-f]{64}, actual [0-9a-f]{64}"):
        zoo.from_pretrained(entry)
    file.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(CheckpointError, match=r"zoo entry .*tiny.*truncated"):
        zoo.from_pretrained(entry)


def test_a_config_that_does_not_fit_the_weights_is_refused_with_the_tensors(entry):
    cfg_file = entry / "config.yaml"
    cfg = yaml.safe_load(cfg_file.read_text())
    cfg["model"]["head"]["init_args"]["noise_net"]["init_args"]["down_dims"] = [8, 32]
    cfg_file.write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError) as info:
        zoo.from_pretrained(entry)
    msg = str(info.value)
    assert "config.yaml does not match model.safetensors" in msg and str(entry) in msg
    assert "shape mismatch(es) (stages.head." in msg and "config [32" in msg and "vs weights [16" in msg
    # another encoder (the DP3 one): its tensors are missing from the file, the VN ones unexpected
    cfg["model"]["head"]["init_args"]["noise_net"]["init_args"]["down_dims"] = [8, 16]
    cfg["model"]["encoder"] = {"class_path": "equiform.stages.MLPPointEncoder"}
    cfg_file.write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError, match=r"missing tensor\(s\) \(stages\.encoder\..*unexpected tensor\(s\) \(stages\.encoder\."):
        zoo.from_pretrained(entry)


def test_a_config_that_differs_without_changing_shapes_is_refused(entry):
    cfg_file = entry / "config.yaml"
    cfg = yaml.safe_load(cfg_file.read_text())
    cfg["model"]["head"]["init_args"]["num_inference_steps"] = 9
    cfg_file.write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError, match=r"differs from the config model.safetensors was exported with: "
                                               r"model.head.init_args.num_inference_steps = 9 in config.yaml but 4"):
        zoo.from_pretrained(entry)


# ---------------------------------------------------------------------------------- CLI
def _with_eval(folder: Path) -> None:
    """Eval records as `zoo train` writes them, from eval-result dicts (3/5 clean, 1/5 noise, 0/5 rotate)."""
    metrics = json.loads((folder / "metrics.json").read_text())
    results = lambda k: {"successes": k, "episodes": 5, "results": [{"seed": 100000 + i, "success": i < k} for i in range(5)],  # noqa: E731
                         "progress": {"grasped": 0.8, "lifted": k / 5}}
    metrics["eval"] = {name: zoo.eval_summary(results(k)) for name, k in zip(zoo.EVAL_CONDITIONS, (3, 1, 0))}
    zoo.write_metrics(folder, metrics)


def test_zoo_list_table_has_the_entry_numbers_and_dashes_without_metrics(zoo_root, work, tmp_path):
    root = Path(shutil.copytree(zoo_root, tmp_path / "zoo"))
    _with_eval(root / "lift" / "tiny")
    (root / "stack_d1" / "planned").mkdir(parents=True)  # an entry with a config and nothing measured yet
    shutil.copyfile(root / "lift" / "tiny" / "config.yaml", root / "stack_d1" / "planned" / "config.yaml")
    r = equiform("zoo", "list", "--root", str(root), cwd=work)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0].split() == ["entry", "task", "denoiser", "encoder", "contrastive", "head", "params", "size",
                                "clean", "noise", "0.01", "rotate", "180", "yaw", "90", "+", "partial", "0.1", "steps"]
    metrics = json.loads((root / "lift" / "tiny" / "metrics.json").read_text())
    tiny = next(line for line in lines if line.startswith("lift/tiny"))
    size = (root / "lift" / "tiny" / "model.safetensors").stat().st_size
    assert tiny.split() == ["lift/tiny", "lift", "FarthestPointSampler", "VNCanonicalEncoder", "-", "DDIMHead",
                            f"{metrics['parameters']:,}", f"{size / 1e6:.1f}", "MB", "3/5", "(60%)", "1/5", "(20%)",
                            "0/5", "(0%)", "-", "3"]  # no rigid + partial evaluation recorded: a dash
    planned = next(line for line in lines if line.startswith("stack_d1/planned"))
    assert planned.split()[6:] == ["-"] * 7
    md = equiform("zoo", "list", "--root", str(root), "--markdown", cwd=work)
    assert "| lift/tiny | lift | FarthestPointSampler | VNCanonicalEncoder | - | DDIMHead |" in md.stdout
    rows = [line for line in md.stdout.splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in rows}) == 1  # every row has the header's columns


def test_zoo_card_and_show_print_the_measured_numbers(zoo_root, work, tmp_path):
    folder = Path(shutil.copytree(zoo_root / "lift" / "tiny", tmp_path / "tiny"))
    _with_eval(folder)
    r = equiform("zoo", "card", str(folder), cwd=work)
    assert r.returncode == 0, r.stderr[-2000:]
    card = equiform("zoo", "show", str(folder), cwd=work).stdout
    # 3/5: Wilson 95 % interval [23.1 %, 88.2 %]
    assert "| clean | 5 | 60.0% | [23.1%, 88.2%] | grasped 80%, lifted 60% |" in card
    assert "| obs_rotate_deg_180 | 5 | 0.0% | [0.0%, 43.4%] |" in card
    assert "fewer than the protocol's 50" in card


def test_wilson_interval_values():
    assert zoo.wilson_interval(0, 50) == pytest.approx((0.0, 0.07135), abs=1e-5)
    assert zoo.wilson_interval(50, 50) == pytest.approx((0.92865, 1.0), abs=1e-5)
    assert zoo.wilson_interval(25, 50) == pytest.approx((0.36644, 0.63356), abs=1e-5)  # p = 0.5: centre 0.5, half-width 0.13356


def test_zoo_cli_mistakes_are_one_line(work):
    r = equiform("zoo", "show", "zoo:lift/none", "--root", str(work / "nowhere"), cwd=work)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "zoo:lift/none" in r.stderr
    r = equiform("zoo", "train", "lift/x", cwd=work)
    assert r.returncode == 2 and "--config" in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------------- zoo: names in eval and fit
needs_sim = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None, reason="needs the sim extra")


@needs_sim
@pytest.mark.slow
def test_eval_resolves_zoo_names_and_refuses_another_task(zoo_root, work, tmp_path):
    env = {zoo.ZOO_ENV: str(zoo_root)}
    r = equiform("eval", "--checkpoint", "zoo:lift/tiny", "--task", "lift", "--episodes", "1", "--max-steps", "3",
                 "--out", str(tmp_path / "r.json"), cwd=work, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["checkpoint"] == "zoo:lift/tiny" and result["results"][0]["steps"] == 3
    assert set(result["results"][0]["progress"]) == {"grasped", "lifted"}
    r = equiform("eval", "--checkpoint", "zoo:lift/tiny", "--task", "stack_d1", "--episodes", "1", cwd=work, env=env)
    assert r.returncode == 2 and "was trained on task 'lift'" in r.stderr and "pass --task lift" in r.stderr
    r = equiform("eval", "--checkpoint", "zoo:lift/missing", "--task", "lift", "--episodes", "1", cwd=work, env=env)
    assert r.returncode == 2 and "zoo:lift/missing" in r.stderr and "lift/tiny" in r.stderr


@pytest.mark.slow
def test_fit_init_from_a_zoo_entry_starts_from_its_weights_and_normalizer(zoo_root, work):
    """lr 0: the fine-tuned run's weights stay exactly the entry's, so any other start would show."""
    from equiform.io.weights import read_checkpoint

    env = {zoo.ZOO_ENV: str(zoo_root)}
    r = equiform(*fit_args("--trainer.default_root_dir=ft", "--trainer.max_steps=1", "--model.lr=0.0",
                           "--model.init_from=zoo:lift/tiny"), cwd=work, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    state = read_checkpoint(work / "ft" / "checkpoints" / "last.ckpt")["state_dict"]
    tensors, _ = read_weights(zoo_root / "lift" / "tiny")
    for name, t in tensors.items():
        if name.startswith("stages."):
            assert torch.equal(state[name], t), name  # trained stages
            assert torch.equal(state["ema_" + name], t), name  # EMA stages
        else:
            assert torch.equal(state["processor." + name], t), name  # the entry's normalizer, not a refit one
    # a policy config the entry's weights do not fit is refused before training, naming the tensors
    r = equiform(*fit_args("--trainer.default_root_dir=ft2", "--model.init_from=zoo:lift/tiny",
                           "--model.head.init_args.noise_net.init_args.down_dims=[8, 32]"), cwd=work, env=env)
    assert r.returncode == 2 and "--model.init_from 'zoo:lift/tiny'" in r.stderr and "shape mismatch" in r.stderr


@needs_sim
@pytest.mark.slow
def test_zoo_train_runs_every_step_and_a_rerun_skips_them(work, tmp_path):
    root = tmp_path / "zoo"
    args = ["zoo", "train", "lift/e2e", *(a for c in RECIPE for a in ("--config", c)), "--run-dir", str(tmp_path / "run"),
            "--root", str(root), "--episodes", "1", "--max-steps", "3", "--curve-episodes", "1", "--final-checkpoints", "2",
            "--trainer.max_steps=2",
            "--checkpoint.every_n_train_steps=1", "--checkpoint.save_top_k=-1"]
    r = equiform(*args, cwd=work, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    folder = root / "lift" / "e2e"
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["training"]["steps"] == 2 and metrics["training"]["wall_s"] > 0
    assert metrics["training"]["command"].startswith("equiform zoo train lift/e2e --config")
    assert set(metrics["eval"]) == {"clean", "noise_std_0.01", "obs_rotate_deg_180", "rigid_yaw_90_partial_0.1"}
    for name, rec in metrics["eval"].items():
        assert rec["episodes"] == 1 and rec["seeds"] == [100000, 100000] and set(rec["progress"]) == {"grasped", "lifted"}
    assert metrics["eval"]["noise_std_0.01"]["config"]["noise_std"] == 0.01
    assert metrics["eval"]["obs_rotate_deg_180"]["config"]["obs_rotate_deg"] == 180
    rigid = metrics["eval"]["rigid_yaw_90_partial_0.1"]["config"]
    assert (rigid["obs_yaw_deg"], rigid["obs_translate"], rigid["partial"]) == (90, 0.1, 0.1)
    assert metrics["latency"]["median_ms"] > 0 and metrics["latency"]["batch"] == 1
    eq = metrics["equivariance_error"]  # a VN entry: its equivariance error, metres
    assert eq["group"] == "SO3" and 0 <= eq["position_m"] < 1e-3
    kept = sorted((tmp_path / "run" / "checkpoints").glob("*step*.ckpt"))
    assert len(kept) == 2 and [p["step"] for p in metrics["learning_curve"]] == [1, 2]
    assert metrics["learning_curve"][0]["episodes"] == 1 and set(metrics["learning_curve"][0]["progress"]) == {"grasped", "lifted"}
    final = metrics["final_checkpoints"]  # the newest two kept checkpoints on the same initial state
    assert final["steps"] == [1, 2] and final["episodes"] == 1
    assert 0.0 <= final["bootstrap95"][0] <= final["mean_success_rate"] <= final["bootstrap95"][1] <= 1.0
    # the curve evaluated those checkpoints on as many episodes: its points are reused, not rerun
    assert not list((tmp_path / "run").glob("final_step*.json"))
    # the final kept checkpoint holds the exported weights: its curve point is the headline's clean
    # evaluation, not a second run of the same episodes; the step-1 checkpoint was evaluated
    clean = json.loads((tmp_path / "run" / "eval_clean.json").read_text())
    last_point = json.loads((tmp_path / "run" / "curve_step2.json").read_text())
    assert last_point["reused_from"].startswith("eval_clean.json") and last_point["results"] == clean["results"]
    assert "reused_from" not in json.loads((tmp_path / "run" / "curve_step1.json").read_text())
    assert zoo.reference_error(folder) == 0.0  # the backward-compatibility record reproduces here
    obs, action, meta = zoo.read_reference(folder)
    assert meta["weights_sha256"] == metrics["weights"]["sha256"] and action.shape[-1] == 10
    card = (folder / "README.md").read_text()
    assert "### Learning curve" in card and "`raycast` backend" in card and "Mean over the final 2 kept checkpoints" in card
    assert "![learning curve](learning_curve.png)" in card and (folder / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert "# lift/e2e: model card" in card and f"median {metrics['latency']['median_ms']:.1f} ms" in card
    # the rerun finds every step done and changes nothing
    before = (folder / "metrics.json").read_bytes()
    again = equiform(*args, cwd=work, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("done earlier, skipped") == len(zoo_train.TRAIN_STEPS)
    assert (folder / "metrics.json").read_bytes() == before
    # --redo STEP runs that step and the later ones again; the evaluation files are recomputed
    redo = equiform(*args, "--redo", "curve", cwd=work, timeout=900)
    assert redo.returncode == 0, redo.stderr[-3000:]
    assert redo.stdout.count("done earlier, skipped") == [n for n, _ in zoo_train.TRAIN_STEPS].index("curve")
    assert json.loads((folder / "metrics.json").read_text())["learning_curve"] == metrics["learning_curve"]
    bad = equiform(*args, "--redo", "nope", cwd=work)
    assert bad.returncode == 2 and "not a step of zoo train" in bad.stderr
    mask = os.umask(0)
    os.umask(mask)
    for name in ("model.safetensors", "metrics.json", "README.md", "config.yaml"):
        assert (folder / name).stat().st_mode & 0o777 == 0o666 & ~mask, name  # not mkstemp's owner-only 0600


RECIPES = ["lift/full", "lift/dp3", "stack_d1/full", "stack_d1/geo", "stack_d1/contra", "stack_d1/cp",
           "stack_d1/dp3", "stack_d1/full-flow", "stack_d1/full-robust", "stack_d1/cp-robust", "two_arm_lift/full",
           "two_arm_handover/full"]
STEPS = {"stack_d1": 16000, "two_arm_lift": 2500, "two_arm_handover": 2500, "lift": 4000}  # zoo/recipes/cpu.yaml + the task's budget file
# zoo v2 (zoo/recipes/cpu_stack.yaml, docs/recipe.md): the stack_d1 entries train at a peak rate of
# 3e-4 (the paper's 8e-5 before) on 400 demonstrations (the paper's 200 before) for 16,000 steps,
# and keep a checkpoint, a learning-curve point, every 2,000 steps
DEMOS = {"stack_d1": 400, "two_arm_lift": 50, "two_arm_handover": 50, "lift": 200}
STORE = {"stack_d1": "data/stack_d1_400.zarr"}
LR = {"stack_d1": 3.0e-4, "two_arm_lift": 5.0e-4, "two_arm_handover": 5.0e-4, "lift": 8.0e-5}
VAL_EVERY = {"stack_d1": 2000, "two_arm_lift": 500, "two_arm_handover": 500, "lift": 1000}
ROBUST = ["stack_d1/full-robust", "stack_d1/cp-robust"]  # the family trained on augmented clouds


def resolved_recipe(entry: str) -> dict:
    """``equiform fit --config ... --print_config`` of the entry's recipe, run in this process (a
    subprocess per entry spent ~10 s importing torch and Lightning; the CLI's own start-up is
    tested in tests/test_cli_startup.py)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), pytest.raises(SystemExit) as exited:
        cli_main(["fit", *(a for c in zoo_train.recipe_configs(entry) for a in ("--config", str(REPO / c))), "--print_config"])
    assert exited.value.code in (0, None), f"{entry}: exit status {exited.value.code}"
    return yaml.safe_load(printed.getvalue())


def test_every_entry_has_a_recipe_that_parses_and_the_stack_families_share_one():
    assert sorted(yaml.safe_load(zoo_train.recipes_file().read_text())) == sorted(RECIPES)
    recipes = {e: resolved_recipe(e) for e in RECIPES}
    for entry, cfg in recipes.items():
        assert cfg["data"]["recipe"]["init_args"]["task"] == entry.split("/")[0]
        assert cfg["trainer"]["max_steps"] == STEPS[entry.split("/")[0]]
        assert cfg["data"]["n_demo"] == cfg["data"]["recipe"]["init_args"]["episodes"] == DEMOS[entry.split("/")[0]]
        assert cfg["data"]["path"] == STORE.get(entry.split("/")[0], f"data/{entry.split('/')[0]}.zarr")
        assert cfg["model"]["lr"] == pytest.approx(LR[entry.split("/")[0]])
        assert cfg["trainer"]["val_check_interval"] == VAL_EVERY[entry.split("/")[0]]
        assert cfg["model"]["lr_schedule"] == "cosine" and cfg["model"].get("lr_schedule_steps") is None  # over the whole run
        assert cfg["data"]["batch_size"] == 32
        assert cfg["model"]["head"]["init_args"]["noise_net"]["init_args"]["down_dims"] == [48, 96, 192]
    # the stack_d1 rows compare methods: everything but the model's stages is the same, across
    # families too; a family (plain, robust) shares its training augmentation
    stack = [recipes[e] for e in RECIPES if e.startswith("stack_d1/")]
    strip = ("denoiser", "encoder", "contrastive", "head", "augmentation")
    for cfg in stack[1:]:
        assert {k: v for k, v in cfg.items() if k != "model"} == {k: v for k, v in stack[0].items() if k != "model"}
        assert {k: v for k, v in cfg["model"].items() if k not in strip} == \
               {k: v for k, v in stack[0]["model"].items() if k not in strip}
    families: dict[str, list[str]] = {}
    for e in RECIPES:
        if e.startswith("stack_d1/"):
            families.setdefault(json.dumps(recipes[e]["model"].get("augmentation"), sort_keys=True), []).append(e)
    assert sorted(map(sorted, families.values())) == sorted([sorted(ROBUST), sorted(e for e in RECIPES if
                                                                                    e.startswith("stack_d1/") and e not in ROBUST)])
    assert recipes["stack_d1/full"]["model"].get("augmentation") is None
    assert recipes["stack_d1/full-robust"]["model"]["augmentation"]["class_path"] == "equiform.stages.CloudAugmentation"
    # a robust entry is its namesake plus the augmentation (and, for full, the denoiser's outlier step)
    for robust, plain in (("stack_d1/full-robust", "stack_d1/full"), ("stack_d1/cp-robust", "stack_d1/cp")):
        a, b = dict(recipes[robust]["model"]), dict(recipes[plain]["model"])
        den_a, den_b = dict(a.pop("denoiser")["init_args"]), dict(b.pop("denoiser")["init_args"])
        a.pop("augmentation"), b.pop("augmentation")
        assert a == b
        if robust == "stack_d1/full-robust":
            assert den_a.pop("outlier_ratio") == 3.0 and den_b.pop("outlier_ratio") is None
        assert den_a == den_b  # cp-robust keeps plain FPS, as the Canonical Policy baseline does
    stages = {e: (recipes[e]["model"]["denoiser"]["class_path"].rsplit(".", 1)[1],
                  recipes[e]["model"]["encoder"]["class_path"].rsplit(".", 1)[1],
                  recipes[e]["model"]["contrastive"] is not None,
                  recipes[e]["model"]["head"]["class_path"].rsplit(".", 1)[1]) for e in RECIPES}
    assert stages["stack_d1/full"] == ("GeometricDenoiser", "VNCanonicalEncoder", True, "DDIMHead")
    assert stages["stack_d1/geo"] == ("GeometricDenoiser", "VNCanonicalEncoder", False, "DDIMHead")
    assert stages["stack_d1/contra"] == ("FarthestPointSampler", "VNCanonicalEncoder", True, "DDIMHead")
    assert stages["stack_d1/cp"] == ("FarthestPointSampler", "VNCanonicalEncoder", False, "DDIMHead")
    assert stages["stack_d1/dp3"] == ("FarthestPointSampler", "MLPPointEncoder", False, "DDIMHead")
    assert stages["stack_d1/full-flow"] == ("GeometricDenoiser", "VNCanonicalEncoder", True, "FlowMatchingHead")
    assert stages["stack_d1/full-robust"] == stages["stack_d1/full"] and stages["stack_d1/cp-robust"] == stages["stack_d1/cp"]
    assert stages["lift/full"] == stages["stack_d1/full"] and stages["lift/dp3"] == stages["stack_d1/dp3"]
    assert stages["two_arm_lift/full"] == stages["two_arm_handover/full"] == stages["stack_d1/full"]
    assert recipes["two_arm_lift/full"]["model"]["lr"] == 5e-4 and recipes["two_arm_lift/full"]["data"]["schema"] == "robotwin"
    # one two-arm recipe: the handover entry differs from the lift entry by its task (store, run folder) only
    assert recipes["two_arm_handover/full"]["model"] == recipes["two_arm_lift/full"]["model"]


def test_zoo_train_of_an_unknown_entry_lists_the_recipes(work):
    r = equiform("zoo", "train", "stack_d1/nope", cwd=REPO)
    assert r.returncode == 2 and "no recipe for this entry" in r.stderr and "stack_d1/full" in r.stderr
    assert "Traceback" not in r.stderr


def test_final_checkpoints_reuse_a_curve_point_of_as_many_episodes_else_evaluate(tmp_path, monkeypatch):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for step in (2, 4):
        (run / "checkpoints" / f"epoch0-step{step}.ckpt").write_bytes(b"")
    point = lambda k, n: {"episodes": n, "successes": k, "results": [{"seed": 100000 + i, "success": i < k} for i in range(n)]}  # noqa: E731
    (run / "curve_step2.json").write_text(json.dumps(point(1, 2)))  # as many episodes: reused
    (run / "curve_step4.json").write_text(json.dumps(point(1, 5)))  # another number: evaluated again
    (tmp_path / "zoo" / "lift" / "x").mkdir(parents=True)
    monkeypatch.setattr(zoo_train.Entry, "read", classmethod(lambda cls, *a, **k: SimpleNamespace(task="lift")))
    evaluated = []
    monkeypatch.setattr(zoo_train, "evaluate", lambda cfg: evaluated.append(cfg.checkpoint) or point(2, cfg.episodes))
    plan = zoo_train.TrainPlan("lift/x", [], run_dir=run, root=tmp_path / "zoo", episodes=2, final_checkpoints=2)
    state = {"steps": {"export": {"sha256": "0" * 64}}}
    zoo_train.step_final(plan, state)
    assert evaluated == [str(run / "checkpoints" / "epoch0-step4.ckpt")]
    assert not (run / "final_step2.json").exists() and (run / "final_step4.json").is_file()
    assert state["steps"]["final"]["summary"]["steps"] == [2, 4]
    assert state["steps"]["final"]["summary"]["mean_success_rate"] == pytest.approx(0.75)  # (1 + 2) of 4


def test_a_restored_entry_folder_is_exported_again_before_it_is_evaluated(tmp_path, monkeypatch):
    """The export step is done, but the entry folder holds other weights (restored by git, or
    removed): the run exports again rather than evaluating and describing the folder's weights."""
    run, entry = tmp_path / "run", tmp_path / "zoo" / "lift" / "x"
    entry.mkdir(parents=True)
    (entry / "model.safetensors").write_bytes(b"")
    (entry / "metrics.json").write_text(json.dumps({"weights": {"sha256": "b" * 64}}))
    plan = zoo_train.TrainPlan("lift/x", [], run_dir=run, root=tmp_path / "zoo")
    names = [n for n, _ in zoo_train.TRAIN_STEPS]
    done = {n: {"done": True} for n in names}
    run.mkdir()
    (run / "zoo_train.json").write_text(json.dumps({"recipe": {"configs": [], "overrides": []},
                                                     "steps": {**done, "export": {"done": True, "sha256": "a" * 64}}}))
    ran = []
    monkeypatch.setattr(zoo_train, "TRAIN_STEPS", tuple((n, (lambda n: lambda p, st: ran.append(n) or
                                                                st["steps"].__setitem__(n, {"done": True, "sha256": "b" * 64}))(n))
                                                        for n in names))
    log = []
    zoo_train.train_entry(plan, log=log.append)
    assert ran == ["export"] and any("no longer holds the weights this run exported" in m for m in log)
    ran.clear()
    zoo_train.train_entry(plan, log=log.append)  # now the folder holds the recorded export: nothing to do
    assert ran == []
    (entry / "model.safetensors").unlink()  # weights removed: exported again
    zoo_train.train_entry(plan, log=log.append)
    assert ran == ["export"]


def test_final_checkpoints_needs_that_many_kept_checkpoints(tmp_path):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "epoch0-step5.ckpt").write_bytes(b"")
    (tmp_path / "run" / "checkpoints" / "last.ckpt").write_bytes(b"")  # not a kept checkpoint
    plan = zoo_train.TrainPlan("lift/x", [], run_dir=tmp_path / "run", root=tmp_path / "zoo", final_checkpoints=2)
    state = {"steps": {"export": {"sha256": "0" * 64}}}
    with pytest.raises(UserInputError, match="--final-checkpoints 2 but the run kept 1 checkpoints"):
        zoo_train.step_final(plan, state)
    zoo_train.step_final(zoo_train.TrainPlan("lift/x", [], run_dir=tmp_path / "run", root=tmp_path / "zoo"), state)
    assert state["steps"]["final"] == {"done": True, "sha256": "0" * 64, "summary": None}  # off by default


def test_zoo_measure_records_latency_per_thread_count_and_regenerates_the_card(tmp_path, capsys):
    entry = tmp_path / "lift" / "full"
    shutil.copytree(REPO / "zoo" / "lift" / "full", entry)
    before = json.loads((entry / "metrics.json").read_text())
    threads = torch.get_num_threads()
    cli_main(["zoo", "measure", str(entry), "--repeats", "2"])
    printed = capsys.readouterr().out
    metrics = json.loads((entry / "metrics.json").read_text())
    lat = metrics["latency"]
    assert [r["threads"] for r in lat["by_threads"]] == [1, 2] and lat["threads"] == 1 and lat["repeats"] == 2
    assert lat["median_ms"] == lat["by_threads"][0]["median_ms"] > 0 and lat["cpu"] and lat["measured_by"] == "equiform zoo measure"
    assert metrics["equivariance_error"]["group"] == "SO3" and metrics["equivariance_error"]["position_m"] < 1e-3
    assert {k: v for k, v in metrics.items() if k not in ("latency", "equivariance_error")} == \
        {k: v for k, v in before.items() if k not in ("latency", "equivariance_error")}  # nothing else changes
    card = (entry / "README.md").read_text()
    for row in lat["by_threads"]:
        t = row["threads"]
        assert f"{t} thread{'s' if t > 1 else ''}: median {row['median_ms']:.1f} ms" in card
    assert f"1 thread: median {lat['median_ms']:.1f} ms" in printed and torch.get_num_threads() == threads
    for args, message in ((["--repeats", "0"], "--repeats must be >= 1, got 0"), ([], "no reference.safetensors")):
        if not args:
            (entry / "reference.safetensors").unlink()
        with pytest.raises(SystemExit) as exited:
            cli_main(["zoo", "measure", str(entry), *args])
        err = capsys.readouterr().err
        assert exited.value.code == 2 and message in err and err.count("\n") == 1, err


@needs_sim
def test_zoo_evaluate_adds_the_conditions_a_card_lacks_from_the_shipped_weights(tmp_path, capsys):
    entry = tmp_path / "lift" / "full"
    shutil.copytree(REPO / "zoo" / "lift" / "full", entry)
    before = json.loads((entry / "metrics.json").read_text())
    del before["eval"]["rigid_yaw_90_partial_0.1"]  # as a card of the first protocol had it
    (entry / "metrics.json").write_text(json.dumps(before))
    cli_main(["zoo", "evaluate", str(entry), "--episodes", "1", "--max-steps", "3"])
    metrics = json.loads((entry / "metrics.json").read_text())
    rec = metrics["eval"]["rigid_yaw_90_partial_0.1"]  # the one missing condition, and only it
    assert rec["episodes"] == 1 and rec["seeds"] == [100000, 100000] and rec["measured_by"] == "equiform zoo evaluate"
    assert (rec["config"]["obs_yaw_deg"], rec["config"]["obs_translate"], rec["config"]["partial"]) == (90, 0.1, 0.1)
    assert rec["weights_sha256"] == before["weights"]["sha256"]
    assert {k: v for k, v in metrics["eval"].items() if k != "rigid_yaw_90_partial_0.1"} == before["eval"]
    card = (entry / "README.md").read_text()
    assert "| rigid_yaw_90_partial_0.1 | 1 |" in card and "rigid_yaw_90_partial_0.1 by `equiform zoo evaluate`" in card
    assert f"rigid_yaw_90_partial_0.1 {rec['successes']}/1 " in capsys.readouterr().out
    with pytest.raises(SystemExit) as exited:
        cli_main(["zoo", "evaluate", str(entry), "--condition", "rotate", "--episodes", "1"])
    err = capsys.readouterr().err
    assert exited.value.code == 2 and "unknown condition 'rotate'" in err and err.count("\n") == 1, err

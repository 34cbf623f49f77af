"""Inference input validation and safe loading of checkpoints and exported weights.

Every checkpoint here comes from a real 2-step ``Trainer.fit`` on a small synthetic store; the
damaged ones are that file with bits flipped, bytes cut off, keys removed or a config edited.
"""

from __future__ import annotations

import importlib.util
import json
import struct
import subprocess
import sys
import uuid
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from helpers import write_synthetic_store
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule, ZarrEpisodeStore
from equiform import EquiFormPolicy
from equiform.errors import CheckpointError, EquiFormError, UserInputError
from equiform.evaluation import evaluate as ev
from equiform.io.weights import (
    ALLOWED_MODULES_ENV,
    content_sha256,
    read_weights,
    save_weights,
)
from equiform.zoo.loading import load_weights

load_checkpoint = EquiFormPolicy.load_checkpoint_safely

KEYS = ["point_cloud", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    return write_synthetic_store(tmp_path_factory.mktemp("store") / "s.zarr", n_episodes=3, episode_length=20, n_points=64)


@pytest.fixture(scope="module")
def trained(store_path, tmp_path_factory) -> tuple[EquiFormPolicy, Path]:
    """A small DP3 policy after 2 real optimizer steps (EMA on) and its Lightning checkpoint."""
    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("fit")
    policy = EquiFormPolicy.from_config(small_model_config(num_points=32, down_dims=(8, 16)))
    trainer = L.Trainer(
        accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, limit_val_batches=0, enable_checkpointing=False, default_root_dir=str(tmp),
    )
    trainer.fit(policy, datamodule=EpisodeDataModule(str(store_path), batch_size=8, val_ratio=0.2, seed=0))
    ckpt = tmp / "good.ckpt"
    trainer.save_checkpoint(ckpt)
    return policy.eval(), ckpt


def _obs(store_path: Path, step: int = 10) -> dict[str, np.ndarray]:
    store = ZarrEpisodeStore(store_path)
    return {k: store.read(k, step - 1, step + 1) for k in KEYS}


def _act(policy: EquiFormPolicy, obs, seed: int = 0):
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------------- predict_action
def test_one_wide_gripper_is_refused_with_key_and_shapes(trained, store_path):
    policy, _ = trained
    obs = _obs(store_path)
    bad = dict(obs, robot0_gripper_qpos=obs["robot0_gripper_qpos"][:, :1])
    with pytest.raises(UserInputError) as info:
        _act(policy, bad)
    assert isinstance(info.value, ValueError)
    assert str(info.value) == (
        "predict_action: 'robot0_gripper_qpos' has per-step shape (1,), expected (2,) (arm 0 gripper, schema 'mimicgen')"
    )


def test_batch_of_one_state_against_two_clouds_is_refused(trained, store_path):
    policy, _ = trained
    obs = {k: np.stack([v, v]) for k, v in _obs(store_path).items()}  # B = 2
    bad = dict(obs, robot0_eef_pos=obs["robot0_eef_pos"][:1])
    with pytest.raises(UserInputError, match=r"batch sizes differ.*'point_cloud': 2.*'robot0_eef_pos': 1"):
        _act(policy, bad)
    unbatched_state = dict(obs, robot0_eef_pos=obs["robot0_eef_pos"][0])
    with pytest.raises(UserInputError, match=r"'robot0_eef_pos' has shape \(2, 3\), expected \(B, To, 3\)"):
        _act(policy, unbatched_state)


def _bad_inputs(obs: dict[str, np.ndarray]) -> dict[str, tuple[dict, str]]:
    return {
        "eef_pos 4 wide": (dict(obs, robot0_eef_pos=np.concatenate([obs["robot0_eef_pos"], obs["robot0_eef_pos"][:, :1]], 1)),
                           r"'robot0_eef_pos' has per-step shape \(4,\), expected \(3,\)"),
        "quat 3 wide": (dict(obs, robot0_eef_quat=obs["robot0_eef_quat"][:, :3]),
                        r"'robot0_eef_quat' has per-step shape \(3,\), expected \(4,\) \(arm 0 orientation \(quat_xyzw\)"),
        "cloud xy only": (dict(obs, point_cloud=obs["point_cloud"][..., :2]), r"'point_cloud' has per-step shape \(64, 2\)"),
        "cloud fewer points than the sampler": (dict(obs, point_cloud=obs["point_cloud"][:, :10]), r"N >= 32"),
        "steps differ": (dict(obs, robot0_gripper_qpos=obs["robot0_gripper_qpos"][:1]),
                         r"observation steps differs.*'robot0_gripper_qpos': 1"),
        "one step": ({k: v[:1] for k, v in obs.items()}, r"1 observation steps, the policy needs 2"),
        "bool dtype": (dict(obs, robot0_gripper_qpos=obs["robot0_gripper_qpos"] > 0), r"'robot0_gripper_qpos' has dtype bool"),
        "string dtype": (dict(obs, robot0_eef_pos=obs["robot0_eef_pos"].astype(str)), r"'robot0_eef_pos' has dtype <U"),
        "python list": (dict(obs, robot0_eef_pos=obs["robot0_eef_pos"].tolist()), r"'robot0_eef_pos' must be a numpy array"),
        "gripper rank 3": (dict(obs, robot0_gripper_qpos=obs["robot0_gripper_qpos"][:, None]),
                           r"'robot0_gripper_qpos' has shape \(2, 1, 2\), expected \(To, 2\)"),
        "zero quaternion": (dict(obs, robot0_eef_quat=np.zeros_like(obs["robot0_eef_quat"])), r"quaternion of norm 0"),
        "inf cloud": (dict(obs, point_cloud=np.where(np.arange(64)[None, :, None] == 3, np.inf, obs["point_cloud"])),
                      r"'point_cloud' contains NaN or inf"),
    }


BAD_CASES = [
    "eef_pos 4 wide", "quat 3 wide", "cloud xy only", "cloud fewer points than the sampler", "steps differ", "one step",
    "bool dtype", "string dtype", "python list", "gripper rank 3", "zero quaternion", "inf cloud",
]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_observations_are_user_errors_not_torch_errors(trained, store_path, case):
    policy, _ = trained
    cases = _bad_inputs(_obs(store_path))
    assert sorted(cases) == sorted(BAD_CASES)
    bad, pattern = cases[case]
    with pytest.raises(EquiFormError, match=pattern) as info:
        _act(policy, bad)
    assert isinstance(info.value, ValueError) and str(info.value).startswith("predict_action: ")


def test_sliced_schema_keys_are_checked_per_slice():
    """A schema packing both arms into one 16-wide 'endpose' key; a 10-wide one misses arm 1."""
    packed = {
        "point_cloud": {"key": "point_cloud"},
        "arms": [{"eef_pos": {"key": "endpose", "start": 8 * i, "stop": 8 * i + 3},
                  "eef_rot": {"key": "endpose", "start": 8 * i + 3, "stop": 8 * i + 7}, "eef_rot_encoding": "quat_wxyz",
                  "gripper": {"key": "endpose", "start": 8 * i + 7, "stop": 8 * i + 8}, "gripper_dim": 1} for i in range(2)],
    }
    policy = EquiFormPolicy.from_config({**small_model_config(num_points=32, down_dims=(8, 16)), "schema": packed})
    good = {"point_cloud": np.zeros((2, 64, 3), np.float32), "endpose": np.zeros((2, 16), np.float32)}
    assert policy._check_observation(good) is False
    with pytest.raises(UserInputError, match=r"'endpose' has per-step shape \(10,\), expected a last axis whose \[8:11\] "
                                             r"has width 3 \(arm 1 eef position, schema 'custom'\)"):
        policy.predict_action(dict(good, endpose=np.zeros((2, 10), np.float32)))


def test_missing_key_is_a_key_error_naming_schema(trained, store_path):
    policy, _ = trained
    obs = _obs(store_path)
    with pytest.raises(KeyError) as info:
        _act(policy, {k: v for k, v in obs.items() if k != "robot0_eef_quat"})
    assert isinstance(info.value, UserInputError) and "'robot0_eef_quat' (schema 'mimicgen'" in str(info.value)


def test_valid_inputs_still_predict_batched_equal_to_single(trained, store_path):
    policy, _ = trained
    a, b = _obs(store_path, 5), _obs(store_path, 12)
    single = np.stack([_act(policy, a), _act(policy, b)])
    batched = policy.predict_action({k: torch.from_numpy(np.stack([a[k], b[k]])) for k in KEYS},
                                    generator=torch.Generator().manual_seed(0))
    assert batched.shape == (2, 8, 10)
    # row 0 of the batch draws the same noise as the single call; batched float32 kernels differ
    # from unbatched ones by ~1e-5 on these O(1) values
    assert np.abs(batched[0].numpy() - single[0]).max() < 1e-4
    longer = {k: np.concatenate([v[:1], v]) for k, v in a.items()}  # a 3-step history is cut to the last 2
    assert np.array_equal(_act(policy, longer), single[0])


# ---------------------------------------------------------------------------------- Lightning checkpoints
def _damaged(src: Path, dst: Path, edit) -> Path:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    edit(ckpt)
    torch.save(ckpt, dst)
    return dst


def test_good_checkpoint_loads_and_predicts_like_lightning(trained, store_path):
    policy, ckpt = trained
    safe = EquiFormPolicy.load_checkpoint_safely(str(ckpt))
    plain = EquiFormPolicy.load_from_checkpoint(str(ckpt), map_location="cpu", weights_only=True).eval()
    obs = _obs(store_path)
    assert np.array_equal(_act(safe, obs), _act(plain, obs))
    assert np.array_equal(_act(safe, obs), _act(policy, obs))
    assert safe.hparams["head"]["class_path"] == "equiform.stages.DDIMHead"  # the config survives, for export


def test_nan_weight_checkpoint_is_refused_at_load_naming_the_tensor(trained, store_path, tmp_path):
    _, ckpt = trained
    name = "ema_stages.head.noise_net.final.1.weight"

    def poison(c):
        assert name in c["state_dict"], sorted(c["state_dict"])[-5:]
        c["state_dict"][name].view(-1)[3] = float("nan")

    bad = _damaged(ckpt, tmp_path / "nan.ckpt", poison)
    # the original failure: Lightning loads it and the policy fails only when it acts
    plain = EquiFormPolicy.load_from_checkpoint(str(bad), map_location="cpu", weights_only=True).eval()
    with pytest.raises(RuntimeError, match="non-finite actions"):
        _act(plain, _obs(store_path))
    with pytest.raises(CheckpointError, match=rf"nan.ckpt'.*1 tensor\(s\) hold NaN or inf: {name} \(1 NaN, 0 inf"):
        EquiFormPolicy.load_checkpoint_safely(str(bad))
    with pytest.raises(CheckpointError, match=rf"--checkpoint: checkpoint .*{name}"):
        ev.load_policy(str(bad), "stack_d1")


@pytest.mark.slow  # a subprocess importing the CLI: ~5 s alone, more on a busy machine
@pytest.mark.skipif(importlib.util.find_spec("robosuite") is None, reason="equiform eval needs the sim extra")
def test_nan_checkpoint_in_equiform_eval_is_one_line_exit_2(trained, tmp_path):
    _, ckpt = trained
    bad = _damaged(ckpt, tmp_path / "inf.ckpt", lambda c: c["state_dict"]["processor.normalizer.points_scale"].fill_(float("inf")))
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "eval", "--checkpoint", str(bad), "--task", "stack_d1",
                        "--episodes", "1"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "processor.normalizer.points_scale (0 NaN, 1 inf of 1)" in r.stderr and "Traceback" not in r.stderr


def _without(key):
    return lambda c: c.pop(key)


@pytest.mark.parametrize(
    ("case", "pattern"),
    [
        ("truncated", r"truncated or not a torch file"),
        ("empty", r"empty file \(0 bytes\)"),
        ("random bytes", r"truncated or not a torch file"),
        ("bare state dict", r"not a Lightning checkpoint: no 'state_dict' \(it is a bare state dict of \d+ tensors"),
        ("no lightning version", r"not a Lightning checkpoint: no 'pytorch-lightning_version'"),
        ("no hyper_parameters", r"missing hyper_parameters \['encoder', 'head'\]: not saved by equiform fit"),
        ("a list", r"not a Lightning checkpoint: the file holds a list"),
        ("weights mismatch", r"weights do not fit the policy its hyper_parameters describe"),
        ("missing", r"no such file"),
    ],
)
def test_damaged_checkpoints_give_named_reasons(trained, tmp_path, case, pattern):
    _, ckpt = trained
    path = tmp_path / f"{case.replace(' ', '_')}.ckpt"
    raw = ckpt.read_bytes()
    if case == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "random bytes":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif case == "bare state dict":
        torch.save(torch.load(ckpt, weights_only=True)["state_dict"], path)
    elif case == "no lightning version":
        _damaged(ckpt, path, _without("pytorch-lightning_version"))
    elif case == "no hyper_parameters":
        _damaged(ckpt, path, _without("hyper_parameters"))
    elif case == "a list":
        torch.save([torch.zeros(3)], path)
    elif case == "weights mismatch":  # the config says 16-wide, the weights are 8/16-wide
        _damaged(ckpt, path, lambda c: c["hyper_parameters"]["head"]["init_args"]["noise_net"]["init_args"].update(down_dims=[16, 32]))
    with pytest.raises(CheckpointError, match=pattern) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


class _Payload:
    """Unpickling it would create a marker file (a crafted pickle)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "ran"))


def test_pickled_code_in_a_checkpoint_is_refused_without_running(trained, tmp_path):
    _, ckpt = trained
    marker = tmp_path / "PICKLE_RAN"
    bad = _damaged(ckpt, tmp_path / "pickle.ckpt", lambda c: c.update(extra=_Payload(str(marker))))
    with pytest.raises(CheckpointError, match=r"pickle.ckpt'.*pickled Python objects that a weights-only load refuses"):
        load_checkpoint(bad)
    assert not marker.exists()


def _evil_module(tmp_path: Path, monkeypatch) -> tuple[str, Path]:
    """A module on sys.path that writes a marker file when imported."""
    name = f"evil_{uuid.uuid4().hex[:8]}"
    marker = tmp_path / f"{name}.imported"
    (tmp_path / f"{name}.py").write_text(f"from pathlib import Path\nPath({str(marker)!r}).write_text('imported')\nclass Enc:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, name, raising=False)
    return name, marker


@pytest.mark.parametrize("where", ["class_path", "plain string", "nested init_args", "_instantiator"])
def test_class_path_outside_the_allow_list_is_refused_before_import(trained, tmp_path, monkeypatch, where):
    _, ckpt = trained
    name, marker = _evil_module(tmp_path, monkeypatch)
    path = f"{name}.Enc"

    def edit(c):
        hp = c["hyper_parameters"]
        if where == "class_path":
            hp["encoder"] = {"class_path": path}
        elif where == "plain string":
            hp["encoder"] = path
        elif where == "nested init_args":
            hp["head"]["init_args"]["noise_net"]["class_path"] = path
        else:
            hp["_instantiator"] = f"{name}.instantiate"

    bad = _damaged(ckpt, tmp_path / "evil.ckpt", edit)
    with pytest.raises(CheckpointError, match=rf"evil.ckpt'.*'{name}\.\w+' names a module outside the import allow-list") as info:
        EquiFormPolicy.load_checkpoint_safely(str(bad))
    assert ALLOWED_MODULES_ENV in str(info.value)
    with pytest.raises(CheckpointError, match=name):
        ev.load_policy(str(bad), "stack_d1")
    assert not marker.exists(), "the module was imported before the checkpoint was refused"


def test_allow_list_extension_by_env_and_argument(trained, tmp_path, monkeypatch):
    """Allowed modules are imported (marker appears); the wrong class is then refused by name."""
    _, ckpt = trained
    name, marker = _evil_module(tmp_path, monkeypatch)
    bad = _damaged(ckpt, tmp_path / "other.ckpt", lambda c: c["hyper_parameters"].update(encoder={"class_path": f"{name}.Enc"}))
    with pytest.raises(CheckpointError, match=r"hyper_parameters do not build an EquiFormPolicy"):
        load_checkpoint(bad, allowed_modules=[name])
    assert marker.read_text() == "imported"
    marker.unlink()
    monkeypatch.delitem(sys.modules, name)
    monkeypatch.setenv(ALLOWED_MODULES_ENV, f"somepkg, {name}")
    with pytest.raises(CheckpointError, match=r"hyper_parameters do not build an EquiFormPolicy"):
        load_checkpoint(bad)
    assert marker.exists()


# ---------------------------------------------------------------------------------- exported weights
def _header(file: Path) -> tuple[int, dict]:
    raw = file.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    return n, json.loads(raw[8 : 8 + n])


def test_weights_round_trip_is_exact_and_holds_the_ema_weights(trained, store_path, tmp_path):
    policy, _ = trained
    file = save_weights(policy, tmp_path / "entry")
    assert file == tmp_path / "entry" / "model.safetensors"
    assert sorted(p.name for p in file.parent.iterdir()) == ["model.safetensors"]  # no temp file left
    tensors, meta = read_weights(file.parent)
    assert meta["sha256"] == content_sha256(tensors, meta) and len(meta["sha256"]) == 64
    assert json.loads(meta["config"])["head"]["class_path"] == "equiform.stages.DDIMHead"
    ema = policy.ema_stages.state_dict()
    assert all(torch.equal(tensors[f"stages.{k}"], v) for k, v in ema.items())
    differs = [k for k, v in policy.stages.state_dict().items() if v.is_floating_point() and not torch.equal(v, ema[k])]
    assert differs, "after 2 steps the EMA weights should differ from the trained ones"
    assert set(tensors) == {f"stages.{k}" for k in ema} | {f"normalizer.{k}" for k in policy.normalizer.state_dict()}
    loaded = load_weights(file)
    obs = _obs(store_path)
    assert np.array_equal(_act(loaded, obs), _act(policy, obs))
    if importlib.util.find_spec("robosuite") is None:  # the core install: eval's task check needs the sim extra
        return
    rollout = ev.load_policy(str(file.parent), "stack_d1")
    assert isinstance(rollout, ev.CheckpointPolicy) and rollout.act(obs).shape == (8, 10)


def test_weights_with_a_flipped_payload_byte_are_refused(trained, tmp_path):
    policy, _ = trained
    file = save_weights(policy, tmp_path / "w.safetensors")
    n, header = _header(file)
    recorded = header["__metadata__"]["sha256"]
    info = header["stages.head.noise_net.final.1.weight"]
    raw = bytearray(file.read_bytes())
    raw[8 + n + info["data_offsets"][0] + 2] ^= 0x01  # one bit of one float32 weight
    file.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError) as err:
        load_weights(file)
    msg = str(err.value)
    assert f"weights file {str(file)!r}: content hash mismatch: recorded {recorded}, actual " in msg
    actual = msg.split("actual ")[1].split(";")[0]
    assert len(actual) == 64 and actual != recorded
    with pytest.raises(CheckpointError, match="--checkpoint: weights file .*content hash mismatch"):
        ev.load_policy(str(file), "stack_d1")


def test_weights_with_an_edited_config_are_refused(trained, tmp_path):
    policy, _ = trained
    file = save_weights(policy, tmp_path / "w.safetensors")
    raw = file.read_bytes()
    edited = raw.replace(b'\\"num_points\\": 32', b'\\"num_points\\": 31')  # same length: the header still parses
    assert edited != raw and len(edited) == len(raw)
    file.write_bytes(edited)
    with pytest.raises(CheckpointError, match="content hash mismatch"):
        load_weights(file)


@pytest.mark.parametrize("keep", [0.5, 0.999, 6 / 1_000_000])
def test_truncated_weights_are_refused(trained, tmp_path, keep):
    policy, _ = trained
    file = save_weights(policy, tmp_path / "w.safetensors")
    raw = file.read_bytes()
    file.write_bytes(raw[: max(6, int(len(raw) * keep))])
    with pytest.raises(CheckpointError, match=rf"weights file '{file}': truncated"):
        load_weights(file)


def test_expected_hash_and_wrong_files(trained, tmp_path):
    policy, ckpt = trained
    file = save_weights(policy, tmp_path / "w.safetensors")
    _, meta = read_weights(file)
    assert load_weights(file, expected_sha256=meta["sha256"]) is not None
    with pytest.raises(CheckpointError, match=rf"content hash {meta['sha256']} is not the expected 0+"):
        load_weights(file, expected_sha256="0" * 64)
    with pytest.raises(CheckpointError, match=r"no such file"):
        load_weights(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match=r"looks like an exported weights file"):
        load_checkpoint(file)
    with pytest.raises(CheckpointError, match=r"truncated or not a safetensors file"):
        load_weights(ckpt)  # a Lightning checkpoint is not a weights file
    nan_policy = EquiFormPolicy.load_checkpoint_safely(str(ckpt))
    next(nan_policy.ema_stages.parameters()).data[0] = float("nan")
    with pytest.raises(CheckpointError, match=r"save_weights: 1 tensor\(s\) hold NaN"):
        save_weights(nan_policy, tmp_path / "nan")
    assert not (tmp_path / "nan" / "model.safetensors").exists()


@pytest.mark.slow  # a subprocess importing the CLI
def test_eval_without_the_sim_extra_says_what_to_install(trained, tmp_path):
    _, ckpt = trained
    # robosuite made unimportable, as in the core install (`pip install -e .`)
    code = ("import sys; sys.modules['robosuite'] = None; from equiform.cli import main; "
            f"main(['eval', '--checkpoint', {str(ckpt)!r}, '--task', 'lift', '--episodes', '1'])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "needs the 'sim' extra (missing module 'robosuite'): pip install -e '.[sim]'" in r.stderr
    assert "Traceback" not in r.stderr



def test_load_from_checkpoint_refuses_to_unpickle(trained):
    _, ckpt = trained
    with pytest.raises(UserInputError, match="weights_only=False is refused"):
        EquiFormPolicy.load_from_checkpoint(str(ckpt), weights_only=False)

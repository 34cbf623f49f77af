"""A training run → an entry folder, and what is measured on an entry: latency, equivariance
error, the backward-compatibility reference (a stored observation and the entry's actions on it)."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from datamodules.store import ZarrEpisodeStore
from equiform.errors import CheckpointError
from equiform.io.atomic import atomic_path
from equiform.io.entries import (
    CONFIG_FILE,
    METRICS_FILE,
    REFERENCE_FILE,
    REPO_ROOT,
    STAGE_ROLES,
    Entry,
    plain,
    read_json,
    read_yaml,
    recipe_args,
    task_of_config,
)
from equiform.io.weights import read_checkpoint
from equiform.model.policy import EquiFormPolicy
from equiform.runtime import cpu_model
from equiform.stages.encoders import EquivariantEncoder
from equiform.testing import policy_equivariance_error
from equiform.zoo.loading import (
    config_differences,
    from_pretrained,
    save_pretrained,
    write_metrics,
)

REFERENCE_SEED = 0


def find_run_config(checkpoint: str | Path) -> Path | None:
    """The run's ``config.yaml`` for a checkpoint in ``<root>/checkpoints/``: next to it, in
    ``<root>/``, or the newest ``<root>/lightning_logs/version_*/config.yaml`` (LightningCLI's place)."""
    ckpt = Path(checkpoint)
    run = ckpt.parent.parent
    candidates = [ckpt.parent / CONFIG_FILE, run / CONFIG_FILE]
    candidates += sorted(run.glob(f"*/version_*/{CONFIG_FILE}"), key=lambda p: p.stat().st_mtime, reverse=True)
    return next((c for c in candidates if c.is_file()), None)


def export(
    checkpoint: str | Path,
    directory: str | Path,
    run_config: str | Path | None = None,
    task: str | None = None,
    allowed_modules: Iterable[str] | None = None,
) -> Path:
    """A Lightning checkpoint (+ its run's ``config.yaml``) → an entry folder.

    The checkpoint is inspected and loaded weights-only (:func:`equiform.io.weights.load_checkpoint`);
    ``config.yaml`` is copied verbatim after checking that its ``model`` stages are the checkpoint's.
    ``metrics.json`` records the training steps and epochs, the data recipe and the weights' hash;
    measured results of earlier exports are kept only if the weights are the same.
    """
    checkpoint = Path(checkpoint)
    ckpt = read_checkpoint(checkpoint, allowed_modules)
    config_path = Path(run_config) if run_config else find_run_config(checkpoint)
    if config_path is None or not config_path.is_file():
        raise CheckpointError(
            f"checkpoint {str(checkpoint)!r}: no run config.yaml found next to it or in its run's lightning_logs/; "
            f"pass the config the run was trained with (`equiform zoo export CKPT DIR --config RUN/config.yaml`)"
        )
    config = read_yaml(config_path)
    model = (config.get("model") or {})
    diffs = [d for role in STAGE_ROLES if role in model
             for d in config_differences(model[role], plain(ckpt["hyper_parameters"].get(role)), f"model.{role}")]
    if diffs:
        raise CheckpointError(
            f"{str(config_path)!r} is not the config of checkpoint {str(checkpoint)!r}: {'; '.join(diffs[:3])}; pass the "
            f"run's own config.yaml with --config"
        )
    policy = EquiFormPolicy.load_checkpoint_safely(str(checkpoint), allowed_modules=allowed_modules)
    data = config.get("data") or {}
    metrics = {
        "task": task or task_of_config(config),
        "training": {"steps": int(ckpt.get("global_step", 0)), "epochs": int(ckpt.get("epoch", 0)),
                     "seed": config.get("seed_everything")},
        "data": {**{k: data.get(k) for k in ("path", "n_demo", "seed", "batch_size") if k in data},
                 **({"recipe": recipe_args(data)} if recipe_args(data) else {})},
    }
    old_path = Path(directory) / METRICS_FILE
    if old_path.is_file():  # keep what `zoo train` recorded about the run (wall time, machine, ...)
        old = read_json(old_path)
        metrics["training"] = {**old.get("training", {}), **metrics["training"]}
        metrics["data"] = {**old.get("data", {}), **metrics["data"]}
    return save_pretrained(policy, directory, config=config_path, metrics=metrics)


def machine_description() -> str:
    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU"
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, {dev}, torch {torch.__version__}"


def git_commit() -> str:
    """``HEAD`` of the repository (``+dirty`` with uncommitted changes); ``unknown`` outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if head.returncode != 0:
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def store_observation(policy: EquiFormPolicy, store_path: str | Path, step: int = 0) -> dict[str, torch.Tensor]:
    """``n_obs_steps`` raw frames of a store (per key ``(To, ...)``, the policy's dtype) for measurements."""
    store = ZarrEpisodeStore(store_path)
    dtype = next(policy.parameters()).dtype
    n = policy.n_obs_steps
    return {k: torch.from_numpy(store.read(k, step, step + n)).to(dtype) for k in policy.schema.observation_keys()}


LATENCY_THREADS = (1, 2)  # the thread counts a card reports (`equiform eval` and `serve` infer on one)


def measure_latency(policy: EquiFormPolicy, obs: Mapping[str, torch.Tensor], repeats: int = 20, warmup: int = 3,
                    threads: Iterable[int] = LATENCY_THREADS) -> dict[str, Any]:
    """``predict_action`` wall time at batch 1 (one raw observation), milliseconds, with each torch
    thread count in ``threads`` in turn (restored afterwards). The top-level figures are the first
    count's; ``by_threads`` holds every count's, ``cpu`` names the processor."""
    counts = list(threads)
    if not counts or any(t < 1 for t in counts):
        raise ValueError(f"measure_latency: threads must be positive counts, got {counts}")
    before = torch.get_num_threads()
    gen = torch.Generator().manual_seed(0)
    by_threads = []
    try:
        for count in counts:
            torch.set_num_threads(count)
            times = []
            for i in range(warmup + repeats):
                start = time.perf_counter()
                policy.predict_action(obs, generator=gen)
                if i >= warmup:
                    times.append((time.perf_counter() - start) * 1e3)
            times.sort()
            by_threads.append({"threads": count, "median_ms": round(statistics.median(times), 3),
                               "p90_ms": round(times[int(0.9 * (len(times) - 1))], 3)})
    finally:
        torch.set_num_threads(before)
    return {**by_threads[0], "repeats": repeats, "batch": 1, "device": str(next(policy.parameters()).device),
            "cpu": cpu_model(), "by_threads": by_threads}


def measure_entry(directory: str | Path, repeats: int = 20) -> dict[str, Any]:
    """Measure an entry folder again on this machine: latency (:func:`measure_latency`) and the
    equivariance error, on the observation of its ``reference.safetensors`` (the first frames of
    its training store, as ``zoo train`` measures); both go into its ``metrics.json``, which is
    returned. The card is not rewritten here (:func:`equiform.zoo.cards.write_card`)."""
    directory = Path(directory)
    metrics = read_json(directory / METRICS_FILE)
    obs, _, _ = read_reference(directory)
    policy = from_pretrained(directory)
    metrics["latency"] = {**measure_latency(policy, obs, repeats), "measured_by": "equiform zoo measure",
                          "date": time.strftime("%Y-%m-%d")}
    metrics["equivariance_error"] = measure_equivariance(policy, obs)
    write_metrics(directory, metrics)
    return metrics


def measure_equivariance(policy: EquiFormPolicy, obs: Mapping[str, torch.Tensor], n: int = 20) -> dict[str, Any] | None:
    """Equivariance error of a VN entry (:func:`equiform.testing.policy_equivariance_error`); ``None``
    for a world-frame encoder (nothing to measure)."""
    encoder = policy.inference_stages.encoder
    if not isinstance(encoder, EquivariantEncoder):
        return None
    group = str(encoder.group)
    group = group if group in ("SO3", "SO2") else "SO3"
    err = policy_equivariance_error(policy, obs, group=group, n=n)  # type: ignore[arg-type]
    return {"position_m": err.position_m, "rotation": err.rotation, "group": group, "n": n}


def write_reference(directory: str | Path, obs: Mapping[str, torch.Tensor], seed: int = REFERENCE_SEED) -> Path:
    """Store ``obs`` and the entry's ``predict_action(obs)`` (sampling noise from ``seed``) as
    ``reference.safetensors``: the backward-compatibility record of the entry (as LeRobot keeps one
    per policy). A later version of the code must reproduce the actions from the weights."""
    directory = Path(directory)
    policy = from_pretrained(directory)
    obs = {k: v.detach().to(torch.float32).contiguous() for k, v in obs.items()}
    action = torch.as_tensor(policy.predict_action(obs, generator=torch.Generator().manual_seed(seed)))
    sha = Entry.read(directory).metrics.get("weights", {}).get("sha256", "")
    tensors = {**{f"obs.{k}": v for k, v in obs.items()}, "action": action.to(torch.float32).contiguous()}
    out = directory / REFERENCE_FILE
    with atomic_path(out) as tmp:  # never a half-written reference under the final name
        save_file(tensors, str(tmp), metadata={"seed": str(seed), "weights_sha256": str(sha), "torch": torch.__version__})
    return out


def read_reference(directory: str | Path) -> tuple[dict[str, torch.Tensor], torch.Tensor, dict[str, str]]:
    """``(observation, actions, metadata)`` of an entry's ``reference.safetensors``."""
    file = Path(directory) / REFERENCE_FILE
    if not file.is_file():
        raise CheckpointError(f"zoo entry {str(directory)!r}: no {REFERENCE_FILE} (write it with zoo train's reference step)")
    with safe_open(str(file), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
        meta = dict(f.metadata() or {})
    obs = {k.removeprefix("obs."): v for k, v in tensors.items() if k.startswith("obs.")}
    return obs, tensors["action"], meta


def reference_error(directory: str | Path) -> float:
    """Largest absolute difference between the entry's actions now and its stored reference."""
    obs, expected, meta = read_reference(directory)
    policy = from_pretrained(directory)
    got = torch.as_tensor(policy.predict_action(obs, generator=torch.Generator().manual_seed(int(meta.get("seed", 0)))))
    if got.shape != expected.shape:
        raise CheckpointError(f"zoo entry {str(directory)!r}: actions {tuple(got.shape)} vs reference {tuple(expected.shape)}")
    return float((got.to(torch.float32) - expected).abs().max())

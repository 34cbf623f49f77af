"""The model zoo: trained policies as folders that load in one line, with generated model cards.

An **entry** is a folder ``zoo/<task>/<variant>/`` (the layout of torchvision's weights and of a
Hugging Face model repository)::

    config.yaml        the complete class_path config it was trained with (model + data + trainer),
                       as LightningCLI writes it into the run directory
    model.safetensors  EMA (inference) weights + normalizer buffers, the policy config as JSON and a
                       SHA-256 content hash (equiform.weights.save_weights); nothing pickled
    metrics.json       what was measured, machine readable (eval with Wilson intervals, progress,
                       latency, equivariance error, training steps, wall time, machine, commit, data)
    README.md          the model card, generated from metrics.json + config.yaml (:func:`write_card`)
    reference.safetensors  a stored observation and the entry's predict_action output on it (seed 0):
                       the backward-compatibility record a later version must reproduce

Names: ``zoo:<task>/<variant>`` (or ``<task>/<variant>`` for :func:`load`) is an entry under
:func:`zoo_root` (the repository's ``zoo/``, or ``$EQUIFORM_ZOO``); ``hf:<owner>/<repo>[/<folder>][@<rev>]``
downloads an entry from the Hugging Face Hub (optional extra ``hub``: ``pip install equiform[hub]``);
anything else is a folder (or a ``*.safetensors`` file). :func:`resolve` turns a name into a folder.

Loading (:func:`from_pretrained`) never unpickles: it verifies the file's hash
(:func:`equiform.weights.read_weights`), builds the policy from the entry's ``config.yaml`` and
refuses, naming the entry and what mismatched, a config whose tensors do not fit the weights
(missing, unexpected, shape-mismatched) or that differs from the config the weights were exported with.

Reproduction (:func:`train_entry`, ``equiform zoo train``) is a sequence of resumable steps, each a
function: :func:`step_config`, :func:`step_data`, :func:`step_fit`, :func:`step_export`,
:func:`step_evaluate`, :func:`step_curve`, :func:`step_measure`, :func:`step_reference`, :func:`step_card`; a finished step is recorded in the
run directory's ``zoo_train.json`` and skipped when the command runs again.
"""

from __future__ import annotations

import builtins
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from equiform.errors import CheckpointError, EquiFormError, UserInputError
from equiform.fit_time import describe as describe_fit_time
from equiform.fit_time import fit_time
from equiform.stats import success_summary, wilson_interval  # noqa: F401  (wilson_interval: zoo.wilson_interval, as before)
from equiform.weights import WEIGHTS_FILENAME, load_weights, publish, read_weights, save_weights

if TYPE_CHECKING:
    import torch

    from equiform.policy import EquiFormPolicy

REPO_ROOT = Path(__file__).resolve().parents[1]
ZOO_ENV = "EQUIFORM_ZOO"
ZOO_PREFIX = "zoo:"
HUB_PREFIX = "hf:"
CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.json"
CARD_FILE = "README.md"
REFERENCE_FILE = "reference.safetensors"  # a stored observation and this entry's actions on it
REFERENCE_SEED = 0
METRICS_FORMAT_VERSION = 1
STAGE_ROLES = ("denoiser", "encoder", "contrastive", "head")
#: evaluation conditions of a card: name -> ``EvalConfig`` overrides (the issue's protocol)
EVAL_CONDITIONS: dict[str, dict[str, float]] = {
    "clean": {},
    "noise_std_0.01": {"noise_std": 0.01},
    "obs_rotate_deg_180": {"obs_rotate_deg": 180.0},
}
MIN_CARD_EPISODES = 50  # the protocol: >= 50 initial states (seeds 100000+)
_NAME = re.compile(r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")


# ---------------------------------------------------------------------------------- names
def zoo_root() -> Path:
    """The folder holding the entries: ``$EQUIFORM_ZOO`` or the repository's ``zoo/``."""
    return Path(os.environ.get(ZOO_ENV) or REPO_ROOT / "zoo")


def entry_name(name: str) -> str:
    """``"zoo:stack_d1/full"`` or ``"stack_d1/full"`` → ``"stack_d1/full"`` (checked)."""
    bare = name.removeprefix(ZOO_PREFIX).strip("/")
    if not _NAME.match(bare):
        raise UserInputError(f"zoo entry name {name!r}: expected {ZOO_PREFIX}<task>/<variant> (e.g. zoo:stack_d1/full)")
    return bare


def entry_path(name: str, root: str | Path | None = None) -> Path:
    """The folder of entry ``name`` under ``root`` (default :func:`zoo_root`); it may not exist yet."""
    return Path(root or zoo_root()) / entry_name(name)


def is_zoo_name(name: str) -> bool:
    return name.startswith(ZOO_PREFIX)


def resolve(name_or_path: str | Path, root: str | Path | None = None) -> Path:
    """A zoo name, a Hub id or a path → the local entry folder (or ``*.safetensors`` file).

    - ``zoo:<task>/<variant>``: the entry under ``root``; a missing one lists the entries there;
    - ``hf:<owner>/<repo>[/<folder>][@<revision>]``: downloaded into the Hugging Face cache;
    - a folder holding ``model.safetensors``, or a ``*.safetensors`` file.
    A bare ``<task>/<variant>`` that is not an existing path is read as a zoo name.

    Raises ``CheckpointError`` (a missing entry or file) or ``UserInputError`` (a malformed name).
    """
    text = str(name_or_path)
    if text.startswith(HUB_PREFIX):
        return hub_download(text)
    path = Path(text)
    if not is_zoo_name(text) and (path.exists() or not _NAME.match(text)):
        if path.is_dir() and not (path / WEIGHTS_FILENAME).is_file():
            raise CheckpointError(f"zoo entry {text!r}: folder has no {WEIGHTS_FILENAME} (export one with `equiform zoo export`)")
        if not path.exists():
            raise CheckpointError(f"{text!r}: no such zoo entry folder or weights file")
        return path
    folder = entry_path(text, root)
    if not (folder / WEIGHTS_FILENAME).is_file():
        known = [e.name for e in list_entries(root) if e.has_weights]
        state = "has no " + WEIGHTS_FILENAME + " (not trained yet?)" if folder.is_dir() else "does not exist"
        raise CheckpointError(
            f"zoo entry {ZOO_PREFIX}{entry_name(text)}: {str(folder)!r} {state}; entries with weights under "
            f"{str(Path(root or zoo_root()))!r}: {', '.join(known) or 'none'} (train one with `equiform zoo train`)"
        )
    return folder


def hub_download(spec: str) -> Path:
    """``hf:<owner>/<repo>[/<folder>][@<revision>]`` → the downloaded entry folder (``huggingface_hub``,
    imported only here; install it with the ``hub`` extra)."""
    body, _, revision = spec.removeprefix(HUB_PREFIX).partition("@")
    parts = body.strip("/").split("/")
    if len(parts) < 2 or not all(parts):
        raise UserInputError(f"{spec!r}: expected {HUB_PREFIX}<owner>/<repo>[/<folder>][@<revision>]")
    repo_id, folder = "/".join(parts[:2]), "/".join(parts[2:])
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:
        raise UserInputError(
            f"{spec!r}: downloading from the Hugging Face Hub needs huggingface_hub: pip install 'equiform[hub]' "
            f"(or download the entry folder yourself and pass its path)"
        ) from err
    files = [CONFIG_FILE, WEIGHTS_FILENAME, METRICS_FILE, CARD_FILE]
    patterns = [f"{folder}/{f}" if folder else f for f in files]
    local = Path(snapshot_download(repo_id, revision=revision or None, allow_patterns=patterns))
    return resolve(local / folder if folder else local)


# ---------------------------------------------------------------------------------- entries
# Reading entries and their table (`equiform zoo list`) needs no torch; the functions that build,
# run or measure a policy import it themselves.
def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} is not valid YAML ({err})") from err
    if data is not None and not isinstance(data, dict):
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} must be a mapping, got {type(data).__name__}")
    return data or {}


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} is not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} must be a JSON object")
    return data


def _write_text(path: Path, text: str) -> None:
    """Write next to the target, then rename: an interrupted write never leaves a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    publish(tmp, path)


def _short(stage: Any) -> str:
    """A stage config (``{"class_path": "equiform.stages.X", ...}`` or ``None``) → ``"X"`` or ``"-"``."""
    if isinstance(stage, Mapping) and stage.get("class_path"):
        return str(stage["class_path"]).rsplit(".", 1)[-1]
    return "-"


@dataclass(frozen=True)
class Entry:
    """A zoo entry folder, as read from disk (nothing is built or loaded)."""

    name: str  # "<task>/<variant>" for zoo entries, else the folder path
    path: Path
    config: dict[str, Any] = field(default_factory=dict)  # config.yaml ({} when missing)
    metrics: dict[str, Any] = field(default_factory=dict)  # metrics.json ({} when missing)

    @classmethod
    def read(cls, path: str | Path, name: str | None = None) -> Entry:
        path = Path(path)
        config = _read_yaml(path / CONFIG_FILE) if (path / CONFIG_FILE).is_file() else {}
        metrics = _read_json(path / METRICS_FILE) if (path / METRICS_FILE).is_file() else {}
        return cls(name or str(path), path, config, metrics)

    @property
    def weights(self) -> Path:
        return self.path / WEIGHTS_FILENAME

    @property
    def has_weights(self) -> bool:
        return self.weights.is_file()

    @property
    def model_config(self) -> dict[str, Any]:
        model = self.config.get("model") or {}
        return dict(model.get("init_args", model))

    @property
    def task(self) -> str | None:
        return self.metrics.get("task") or task_of_config(self.config)

    def stages(self) -> dict[str, str]:
        """Role → stage class name (``"-"`` for an absent stage)."""
        return {role: _short(self.model_config.get(role)) for role in STAGE_ROLES}


def _recipe_args(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data.recipe``'s init_args; a config written before the recipe existed (0.1.0: lift/full,
    lift/dp3) has ``generate_task``/``generate_if_missing``/``generate_workers`` instead."""
    recipe = data.get("recipe")
    if isinstance(recipe, Mapping):
        return dict(recipe.get("init_args") or {})
    legacy = {"task": data.get("generate_task"), "episodes": data.get("generate_if_missing"),
              "workers": data.get("generate_workers")}
    return {k: v for k, v in legacy.items() if v is not None}


def task_of_config(config: Mapping[str, Any]) -> str | None:
    """The simulated task a run config trains on: ``data.recipe``'s task, else the store's file name."""
    data = config.get("data") or {}
    data = data.get("init_args", data)
    if _recipe_args(data).get("task"):
        return str(_recipe_args(data)["task"])
    if data.get("path"):
        return Path(str(data["path"])).name.removesuffix(".zarr") or None
    return None


def list_entries(root: str | Path | None = None) -> builtins.list[Entry]:
    """The entries under ``root`` (default :func:`zoo_root`): folders ``<task>/<variant>/`` holding a
    ``config.yaml`` or a ``model.safetensors``, sorted by name. ``equiform.zoo.list()`` is this."""
    base = Path(root or zoo_root())
    if not base.is_dir():
        return []
    found = []
    for folder in sorted(p for p in base.glob("*/*") if p.is_dir()):
        if (folder / CONFIG_FILE).is_file() or (folder / WEIGHTS_FILENAME).is_file():
            found.append(Entry.read(folder, f"{folder.parent.name}/{folder.name}"))
    return found


# ---------------------------------------------------------------------------------- save / load
def _plain(data: Any) -> Any:
    """JSON-plain copy (tuples → lists), as the weights metadata stores the config."""
    return json.loads(json.dumps(data))


def _weights_config(file: Path) -> dict[str, Any]:
    """The policy config recorded in a weights file's metadata (header only; no tensor is read)."""
    from safetensors import safe_open

    try:
        with safe_open(str(file), framework="pt") as f:
            meta = f.metadata() or {}
        return json.loads(meta["config"])
    except Exception as err:  # a damaged header: read_weights gives the precise reason later
        raise CheckpointError(f"weights file {str(file)!r}: no readable policy config in the metadata ({err})") from err


def _weights_shapes(file: Path) -> dict[str, tuple[int, ...]]:
    from safetensors import safe_open

    with safe_open(str(file), framework="pt") as f:
        return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}


def _expected_shapes(policy: EquiFormPolicy) -> dict[str, tuple[int, ...]]:
    """Names and shapes an exported entry of ``policy`` holds (``stages.*``, ``normalizer.*``)."""
    out = {f"stages.{k}": tuple(v.shape) for k, v in policy.stages.state_dict().items()}
    out.update({f"normalizer.{k}": tuple(v.shape) for k, v in policy.normalizer.state_dict().items()})
    return out


def tensor_mismatch(expected: Mapping[str, tuple[int, ...]], actual: Mapping[str, tuple[int, ...]]) -> str:
    """What differs between two name → shape maps, for a message (``""`` when they agree)."""
    missing = sorted(set(expected) - set(actual))
    unexpected = sorted(set(actual) - set(expected))
    shapes = sorted(k for k in set(expected) & set(actual) if tuple(expected[k]) != tuple(actual[k]))

    def few(names: Sequence[str], fmt: Callable[[str], str] = str) -> str:
        more = f" and {len(names) - 4} more" if len(names) > 4 else ""
        return ", ".join(fmt(n) for n in names[:4]) + more

    parts = []
    if missing:
        parts.append(f"{len(missing)} missing tensor(s) ({few(missing)})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected tensor(s) ({few(unexpected)})")
    if shapes:
        parts.append(f"{len(shapes)} shape mismatch(es) ({few(shapes, lambda k: f'{k}: config {[*expected[k]]} vs weights {[*actual[k]]}')})")
    return "; ".join(parts)


def _differences(a: Any, b: Any, where: str) -> builtins.list[str]:
    """Dotted paths where ``a`` (config.yaml) and ``b`` (the weights' config) differ, ``a``'s keys only."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for k in a:
            if k in b:
                out += _differences(a[k], b[k], f"{where}.{k}")
            elif a[k] is not None:
                out.append(f"{where}.{k} = {a[k]!r} (not in the weights' config)")
        return out
    return [] if a == b else [f"{where} = {a!r} in config.yaml but {b!r} in the weights"]


def save_pretrained(
    policy: EquiFormPolicy,
    directory: str | Path,
    config: Mapping[str, Any] | str | Path | None = None,
    metrics: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``policy`` as an entry folder: ``model.safetensors``, ``config.yaml``, ``metrics.json``, ``README.md``.

    Args:
        policy: a policy with a fitted normalizer and a stage config (``EquiFormPolicy.from_config`` or ``fit``).
        directory: the entry folder (created).
        config: the run config (a mapping with a ``model`` section, or a ``config.yaml`` path copied
            verbatim); default ``{"model": <the policy's config>}``.
        metrics: what was measured; default: the parameters and the weights' hash (merged into an
            existing ``metrics.json`` only if that one describes the same weights).

    Returns the folder.
    """
    directory = Path(directory)
    file = save_weights(policy, directory)
    if isinstance(config, (str, Path)):
        shutil.copyfile(config, directory / CONFIG_FILE)
    else:
        cfg = _plain(dict(config)) if config is not None else {"model": _plain(_weights_config(file))}
        _write_text(directory / CONFIG_FILE, yaml.safe_dump(cfg, sort_keys=False))
    base = weights_metrics(policy, file)
    old = _read_json(directory / METRICS_FILE) if (directory / METRICS_FILE).is_file() else {}
    if old.get("weights", {}).get("sha256") == base["weights"]["sha256"]:
        base = {**old, **base}  # the same weights: what was measured on them still holds
    task = (metrics or {}).get("task") or base.get("task") or task_of_config(Entry.read(directory).config)
    merged = {**base, **(dict(metrics) if metrics else {}), "task": task}
    write_metrics(directory, merged)
    write_card(directory)
    return directory


def weights_metrics(policy: EquiFormPolicy, file: Path) -> dict[str, Any]:
    """The part of ``metrics.json`` that describes the weights themselves."""
    from safetensors import safe_open

    with safe_open(str(file), framework="pt") as f:
        sha = (f.metadata() or {}).get("sha256")
    stages = policy.inference_stages
    inference = [m for m in (stages.denoiser, stages.encoder, stages.head) if m is not None]  # contrastive: training only
    return {
        "format_version": METRICS_FORMAT_VERSION,
        "parameters": int(sum(p.numel() for m in inference for p in m.parameters())),
        "weights": {"file": WEIGHTS_FILENAME, "bytes": file.stat().st_size, "sha256": sha},
    }


def write_metrics(directory: str | Path, metrics: Mapping[str, Any]) -> Path:
    path = Path(directory) / METRICS_FILE
    _write_text(path, json.dumps(_plain(dict(metrics)), indent=2) + "\n")
    return path


def from_pretrained(
    name_or_dir: str | Path,
    map_location: str | torch.device = "cpu",
    allowed_modules: Iterable[str] | None = None,
    root: str | Path | None = None,
) -> EquiFormPolicy:
    """Load an entry (``zoo:<task>/<variant>``, ``hf:...``, a folder or a ``*.safetensors`` file) in eval mode.

    The policy is built from the entry's ``config.yaml`` (its ``model`` section; ``schema`` and
    ``window``, which the datamodule resolves at fit time, from the weights' own config), with the
    hash-verified weights. Nothing is unpickled. Raises ``CheckpointError`` naming the entry for a
    missing, truncated or corrupted file (hash), a config whose tensors do not fit the weights
    (missing / unexpected / shape-mismatched, each named) and a config that differs from the one the
    weights were exported with (the differing keys named).
    """
    path = resolve(name_or_dir, root)
    source = f"zoo entry {str(name_or_dir)!r}" + (f" ({str(path)!r})" if str(path) != str(name_or_dir) else "")
    if path.is_file() or not (path / CONFIG_FILE).is_file():  # bare weights: their own config
        try:
            return load_weights(path, allowed_modules=allowed_modules, map_location=map_location)
        except CheckpointError as err:
            raise CheckpointError(f"{source}: {err}") from err
    file = path / WEIGHTS_FILENAME
    entry = Entry.read(path)
    if not entry.model_config:
        raise CheckpointError(f"{source}: {CONFIG_FILE} has no 'model' section (the policy config the entry was trained with)")
    try:
        exported = _weights_config(file)
        config = {**exported, **entry.model_config}
        policy = load_weights(file, config=config, allowed_modules=allowed_modules, map_location=map_location)
    except CheckpointError as err:
        if "do not fit" not in str(err):
            raise CheckpointError(f"{source}: {err}") from err
        from equiform.policy import EquiFormPolicy

        detail = tensor_mismatch(_expected_shapes(EquiFormPolicy.from_config(config)), _weights_shapes(file))
        raise CheckpointError(
            f"{source}: {CONFIG_FILE} does not match {WEIGHTS_FILENAME}: {detail or err}; restore the entry's "
            f"{CONFIG_FILE} or export the entry again (`equiform zoo export CKPT DIR`)"
        ) from err
    diffs = _differences(entry.model_config, exported, "model")
    if diffs:
        more = f" and {len(diffs) - 4} more" if len(diffs) > 4 else ""
        raise CheckpointError(
            f"{source}: {CONFIG_FILE} differs from the config {WEIGHTS_FILENAME} was exported with: "
            f"{'; '.join(diffs[:4])}{more}; the card's numbers were measured with the exported one: restore "
            f"{CONFIG_FILE} or export the entry again"
        )
    return policy


def load(name: str, map_location: str | torch.device = "cpu", root: str | Path | None = None) -> EquiFormPolicy:
    """``equiform.zoo.load("stack_d1/full")``: the entry in eval mode, ready for ``predict_action``."""
    return from_pretrained(name if (Path(name).exists() or str(name).startswith(HUB_PREFIX)) else ZOO_PREFIX + entry_name(name),
                           map_location=map_location, root=root)


def load_into(policy: EquiFormPolicy, name_or_dir: str | Path, root: str | Path | None = None) -> None:
    """Initialize ``policy`` from an entry (``--model.init_from``): its weights into both the trained
    and the EMA stages, and its normalizer. Refuses (``CheckpointError``) weights that do not fit."""
    import torch

    path = resolve(name_or_dir, root)
    tensors, _ = read_weights(path)  # hash verified
    detail = tensor_mismatch(_expected_shapes(policy), {k: tuple(v.shape) for k, v in tensors.items()})
    if detail:
        raise CheckpointError(
            f"--model.init_from {str(name_or_dir)!r} ({str(path)!r}): its weights do not fit this policy's "
            f"config: {detail}; fine-tune with the entry's own stage config (its {CONFIG_FILE})"
        )
    stages = {k.removeprefix("stages."): v for k, v in tensors.items() if k.startswith("stages.")}
    normalizer = {k.removeprefix("normalizer."): v for k, v in tensors.items() if k.startswith("normalizer.")}
    with torch.no_grad():
        policy.stages.load_state_dict(stages, strict=True)
        if policy.ema_stages is not None:
            policy.ema_stages.load_state_dict(stages, strict=True)
        policy.normalizer.load_state_dict(normalizer, strict=True)


# ---------------------------------------------------------------------------------- export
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

    The checkpoint is inspected and loaded weights-only (:func:`equiform.weights.load_checkpoint`);
    ``config.yaml`` is copied verbatim after checking that its ``model`` stages are the checkpoint's.
    ``metrics.json`` records the training steps and epochs, the data recipe and the weights' hash;
    measured results of earlier exports are kept only if the weights are the same.
    """
    from equiform.weights import load_checkpoint, read_checkpoint

    checkpoint = Path(checkpoint)
    ckpt = read_checkpoint(checkpoint, allowed_modules)
    config_path = Path(run_config) if run_config else find_run_config(checkpoint)
    if config_path is None or not config_path.is_file():
        raise CheckpointError(
            f"checkpoint {str(checkpoint)!r}: no run config.yaml found next to it or in its run's lightning_logs/; "
            f"pass the config the run was trained with (`equiform zoo export CKPT DIR --config RUN/config.yaml`)"
        )
    config = _read_yaml(config_path)
    model = (config.get("model") or {})
    diffs = [d for role in STAGE_ROLES if role in model
             for d in _differences(model[role], _plain(ckpt["hyper_parameters"].get(role)), f"model.{role}")]
    if diffs:
        raise CheckpointError(
            f"{str(config_path)!r} is not the config of checkpoint {str(checkpoint)!r}: {'; '.join(diffs[:3])}; pass the "
            f"run's own config.yaml with --config"
        )
    policy = load_checkpoint(checkpoint, allowed_modules=allowed_modules)
    data = config.get("data") or {}
    metrics = {
        "task": task or task_of_config(config),
        "training": {"steps": int(ckpt.get("global_step", 0)), "epochs": int(ckpt.get("epoch", 0)),
                     "seed": config.get("seed_everything")},
        "data": {**{k: data.get(k) for k in ("path", "n_demo", "seed", "batch_size") if k in data},
                 **({"recipe": _recipe_args(data)} if _recipe_args(data) else {})},
    }
    old_path = Path(directory) / METRICS_FILE
    if old_path.is_file():  # keep what `zoo train` recorded about the run (wall time, machine, ...)
        old = _read_json(old_path)
        metrics["training"] = {**old.get("training", {}), **metrics["training"]}
        metrics["data"] = {**old.get("data", {}), **metrics["data"]}
    return save_pretrained(policy, directory, config=config_path, metrics=metrics)


# ---------------------------------------------------------------------------------- card
def eval_summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """An ``equiform eval`` result → the card's record of it (success, Wilson interval, progress)."""
    seeds = [r["seed"] for r in result.get("results", [])]
    return {**success_summary(result["successes"], result["episodes"]),
            "seeds": [min(seeds), max(seeds)] if seeds else None, "progress": dict(result.get("progress", {})),
            "mean_steps": result.get("mean_steps"), "config": dict(result.get("config", {}))}


def _fmt_success(record: Mapping[str, Any] | None) -> str:
    if not record:
        return "-"
    return f"{record['successes']}/{record['episodes']} ({record['success_rate']:.0%})"


def _fmt_bytes(n: int | None) -> str:
    return "-" if n is None else f"{n / 1e6:.1f} MB"


def _fmt_minutes(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds / 60:.1f} min"


def _fmt_fit_time(train: Mapping[str, Any]) -> str:
    """The card's training time: from the run's logs (:mod:`equiform.fit_time`) when recorded, else
    the wall time ``equiform zoo train`` measured around its fit."""
    if train.get("fit_time"):
        return describe_fit_time(train["fit_time"], train.get("steps"))
    return f"wall {_fmt_minutes(train.get('wall_s'))}"


def _fmt_int(n: Any) -> str:
    return "-" if n is None else f"{int(n):,}"


def card_text(entry: Entry, ref: str | None = None) -> str:
    """The model card (Markdown) of ``entry``, from its ``metrics.json`` and ``config.yaml`` only;
    ``ref`` is what loads it (``zoo:<task>/<variant>``, default: the folder path)."""
    ref = ref or str(entry.path)
    m, model = entry.metrics, entry.model_config
    train, data, evals = m.get("training", {}), m.get("data", {}), m.get("eval", {})
    lines = [f"# {entry.name}: model card", "",
             "Generated by `equiform zoo card` from `metrics.json` and `config.yaml`; every number below was "
             "measured by `equiform zoo train` (or the command named with it). Do not edit by hand.", "",
             "## What it is", "", "| stage | class | settings |", "|---|---|---|"]
    # the training augmentation (training only) is listed where an entry was trained with one
    for role in (*STAGE_ROLES, *(("augmentation",) if model.get("augmentation") else ())):
        stage = model.get(role)
        args = dict(stage.get("init_args") or {}) if isinstance(stage, Mapping) else {}
        if role == "head" and isinstance(args.get("noise_net"), Mapping):
            net = args.pop("noise_net")
            args = {"noise_net": _short(net), **{f"{k}": v for k, v in (net.get("init_args") or {}).items() if v is not None}, **args}
        shown = ", ".join(f"{k}={v}" for k, v in args.items() if not isinstance(v, Mapping) and v is not None)
        lines.append(f"| {role} | {_short(stage)} | {shown or '-'} |")
    lines += ["", f"- task: `{entry.task or '-'}`; parameters (inference stages): {_fmt_int(m.get('parameters'))}",
              f"- weights: `{WEIGHTS_FILENAME}`, {_fmt_bytes(m.get('weights', {}).get('bytes'))}, "
              f"sha256 `{m.get('weights', {}).get('sha256', '-')}` (EMA weights + normalizer, no pickled code)", "",
              "## Training", ""]
    command = train.get("command")
    lines.append(f"- command: `{command}`" if command else "- command: -")
    recipe = data.get("recipe") or {"task": data.get("generate_task"), "episodes": data.get("generate_if_missing")}
    lines += [f"- data: task `{recipe.get('task') or entry.task or '-'}`, store `{data.get('path', '-')}`, "
              f"demonstrations {data.get('episodes') or data.get('n_demo') or recipe.get('episodes') or '-'}, "
              f"generator seed {data.get('generator_seed', '-')}",
              f"- steps {_fmt_int(train.get('steps'))}, epochs {_fmt_int(train.get('epochs'))}, batch {data.get('batch_size', '-')}, "
              f"seed {train.get('seed', '-')}",
              f"- training time: {_fmt_fit_time(train)}; "
              f"machine: {train.get('machine', '-')}; commit: `{train.get('commit', '-')}`", "",
              "## Evaluation", "",
              "`equiform eval` in simulation, initial states from seeds 100000 + i; success rate with its 95 % Wilson interval; "
              "progress = fraction of episodes that reached each task stage.", "",
              "| condition | episodes | success | 95 % interval | progress |", "|---|---|---|---|---|"]
    for name in EVAL_CONDITIONS:
        r = evals.get(name)
        if not r:
            lines.append(f"| {name} | - | - | - | - |")
            continue
        prog = ", ".join(f"{k} {v:.0%}" for k, v in r.get("progress", {}).items()) or "-"
        lo, hi = r["wilson95"]
        lines.append(f"| {name} | {r['episodes']} | {r['success_rate']:.1%} | [{lo:.1%}, {hi:.1%}] | {prog} |")
    backends = sorted({str(r.get("config", {}).get("cloud_backend", "render")) for r in evals.values() if r})
    if backends:
        lines += ["", f"Point clouds in evaluation: `{'`, `'.join(backends)}` backend (`equiform eval --cloud-backend`)."]
    curve = m.get("learning_curve") or []
    if curve:
        lines += ["", "### Learning curve", "",
                  "Every checkpoint the run kept (one per validation), evaluated clean on "
                  f"{curve[0]['episodes']} episodes (seeds 100000+; `equiform zoo train --curve-episodes`).", "",
                  "| training step | success | 95 % interval | progress |", "|---|---|---|---|"]
        for p in curve:
            prog = ", ".join(f"{k} {v:.0%}" for k, v in p.get("progress", {}).items()) or "-"
            lines.append(f"| {p['step']} | {p['success_rate']:.1%} | [{p['wilson95'][0]:.1%}, {p['wilson95'][1]:.1%}] | {prog} |")
    lat, eq = m.get("latency", {}), m.get("equivariance_error")
    lines += ["", "## Inference", "",
              "- `predict_action` latency at batch 1: "
              + (f"median {lat['median_ms']:.1f} ms, p90 {lat['p90_ms']:.1f} ms ({lat['device']}, {lat['threads']} threads)"
                 if lat else "-"),
              "- equivariance error of this checkpoint (random rigid transforms): "
              + (f"{eq['position_m']:.2e} m (positions), {eq['rotation']:.2e} (rot6d), {eq['group']}, {eq['n']} motions"
                 if eq else ("not measured (world-frame encoder: not equivariant)" if m.get("latency") else "-")), ""]
    limits = [*m.get("notes", [])]
    episodes = [r["episodes"] for r in evals.values() if r]
    if not evals:
        limits.append("not evaluated yet: run `equiform zoo train` (or evaluate and `equiform zoo card`)")
    elif min(episodes) < MIN_CARD_EPISODES:
        limits.append(f"evaluated on {min(episodes)} episodes, fewer than the protocol's {MIN_CARD_EPISODES}: intervals are wide")
    if _short(model.get("encoder")) == "MLPPointEncoder":
        limits.append("world-frame MLP encoder (DP3 baseline): not equivariant, expect drops under --obs-rotate-deg")
    limits.append("trained and evaluated on simulated scripted demonstrations (robosuite); not validated on a real robot")
    if entry.name != str(entry.path):  # a zoo entry (<task>/<variant>): its acceptance targets
        from equiform.zoo_targets import target_checks

        checks = target_checks(entry.name, m, entry.stages(), entry.path.parent.parent)
        if checks:
            lines += ["## Targets", "", "The zoo's acceptance targets (`zoo/recipes/targets.yaml`), checked on the numbers above.", "",
                      *[f"- {x}" for x in checks], ""]
    lines += ["## Known limits", "", *[f"- {x}" for x in limits], "",
              "## Use", "", "```python", "from equiform import zoo",
              f"policy = zoo.load({ref.removeprefix(ZOO_PREFIX)!r})  # eval mode; policy.predict_action(obs) -> world-frame actions",
              "```", "", f"`equiform eval --checkpoint {ref} --task {entry.task or 'TASK'} --episodes 50`", ""]
    return "\n".join(lines)


def write_card(directory: str | Path, name: str | None = None) -> Path:
    """(Re)generate ``README.md`` of an entry folder from its ``metrics.json`` and ``config.yaml``."""
    directory = Path(directory)
    if not (directory / CONFIG_FILE).is_file() and not (directory / METRICS_FILE).is_file():
        raise CheckpointError(f"zoo entry {str(directory)!r}: neither {CONFIG_FILE} nor {METRICS_FILE}: not an entry folder")
    here = directory.resolve()
    in_zoo = here.parent.parent == zoo_root().resolve()
    name = name or f"{here.parent.name}/{here.name}"  # the zoo layout <task>/<variant>
    path = directory / CARD_FILE
    _write_text(path, card_text(Entry.read(directory, name), f"{ZOO_PREFIX}{name}" if in_zoo else str(directory)))
    return path


def table_rows(entries: Iterable[Entry]) -> tuple[builtins.list[str], builtins.list[builtins.list[str]]]:
    """Header and rows of the zoo table (``equiform zoo list``); ``-`` where nothing was measured."""
    header = ["entry", "task", "denoiser", "encoder", "contrastive", "head", "params", "size",
              "clean", "noise 0.01", "rotate 180", "steps"]
    rows = []
    for e in entries:
        m, ev = e.metrics, e.metrics.get("eval", {})
        size = e.weights.stat().st_size if e.has_weights else None
        rows.append([e.name, e.task or "-", *e.stages().values(), _fmt_int(m.get("parameters")), _fmt_bytes(size),
                     *(_fmt_success(ev.get(c)) for c in EVAL_CONDITIONS), _fmt_int(m.get("training", {}).get("steps"))])
    return header, rows


def format_table(entries: Iterable[Entry], markdown: bool = False) -> str:
    header, rows = table_rows(entries)
    if markdown:
        return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                         + ["| " + " | ".join(r) + " |" for r in rows])
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    return "\n".join("  ".join(str(x).ljust(w) for x, w in zip(r, widths)).rstrip() for r in [header, *rows])


README_START = "<!-- zoo-table:start (generated by `equiform zoo readme`; do not edit) -->"
README_END = "<!-- zoo-table:end -->"


def readme_table(root: str | Path | None = None) -> str:
    """The README's zoo table: ``equiform zoo list --markdown`` of the entries under ``root``."""
    entries = list_entries(root)
    return format_table(entries, markdown=True) if entries else "(no entries yet)"


def update_readme(readme: str | Path, root: str | Path | None = None) -> bool:
    """Replace the block between :data:`README_START` and :data:`README_END` of ``readme`` with
    :func:`readme_table`; returns whether the file changed.

    Raises:
        UserInputError: the file lacks the two markers (the message names them).
    """
    path = Path(readme)
    text = path.read_text()
    start, end = text.find(README_START), text.find(README_END)
    if start < 0 or end < start:
        raise UserInputError(f"{str(path)!r}: no zoo table block; put the lines {README_START!r} and {README_END!r} where it goes")
    new = text[:start + len(README_START)] + "\n" + readme_table(root) + "\n" + text[end:]
    if new != text:
        _write_text(path, new)
    return new != text


# ---------------------------------------------------------------------------------- measurements
def machine_description() -> str:
    import torch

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
    import torch

    from datamodules.store import ZarrEpisodeStore

    store = ZarrEpisodeStore(store_path)
    dtype = next(policy.parameters()).dtype
    n = policy.n_obs_steps
    return {k: torch.from_numpy(store.read(k, step, step + n)).to(dtype) for k in policy.schema.observation_keys()}


def measure_latency(policy: EquiFormPolicy, obs: Mapping[str, torch.Tensor], repeats: int = 20, warmup: int = 3) -> dict[str, Any]:
    """``predict_action`` wall time at batch 1 (one raw observation), milliseconds."""
    import torch

    times = []
    gen = torch.Generator().manual_seed(0)
    for i in range(warmup + repeats):
        start = time.perf_counter()
        policy.predict_action(obs, generator=gen)
        if i >= warmup:
            times.append((time.perf_counter() - start) * 1e3)
    times.sort()
    return {"median_ms": round(statistics.median(times), 3), "p90_ms": round(times[int(0.9 * (len(times) - 1))], 3),
            "repeats": repeats, "batch": 1, "device": str(next(policy.parameters()).device),
            "threads": torch.get_num_threads()}


def measure_equivariance(policy: EquiFormPolicy, obs: Mapping[str, torch.Tensor], n: int = 20) -> dict[str, Any] | None:
    """Equivariance error of a VN entry (:func:`equiform.testing.policy_equivariance_error`); ``None``
    for a world-frame encoder (nothing to measure)."""
    from equiform.stages.encoders import EquivariantEncoder
    from equiform.testing import policy_equivariance_error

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
    import torch
    from safetensors.torch import save_file

    directory = Path(directory)
    policy = from_pretrained(directory)
    obs = {k: v.detach().to(torch.float32).contiguous() for k, v in obs.items()}
    action = torch.as_tensor(policy.predict_action(obs, generator=torch.Generator().manual_seed(seed)))
    sha = Entry.read(directory).metrics.get("weights", {}).get("sha256", "")
    tensors = {**{f"obs.{k}": v for k, v in obs.items()}, "action": action.to(torch.float32).contiguous()}
    out = directory / REFERENCE_FILE
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=directory)
    os.close(fd)
    save_file(tensors, tmp, metadata={"seed": str(seed), "weights_sha256": str(sha), "torch": torch.__version__})
    publish(tmp, out)  # never a half-written reference under the final name
    return out


def read_reference(directory: str | Path) -> tuple[dict[str, torch.Tensor], torch.Tensor, dict[str, str]]:
    """``(observation, actions, metadata)`` of an entry's ``reference.safetensors``."""
    from safetensors import safe_open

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
    import torch

    obs, expected, meta = read_reference(directory)
    policy = from_pretrained(directory)
    got = torch.as_tensor(policy.predict_action(obs, generator=torch.Generator().manual_seed(int(meta.get("seed", 0)))))
    if got.shape != expected.shape:
        raise CheckpointError(f"zoo entry {str(directory)!r}: actions {tuple(got.shape)} vs reference {tuple(expected.shape)}")
    return float((got.to(torch.float32) - expected).abs().max())


# ---------------------------------------------------------------------------------- zoo train
@dataclass
class TrainPlan:
    """What ``equiform zoo train ENTRY`` does (every path relative to the working directory).

    Attributes:
        entry: ``<task>/<variant>``.
        configs: the recipe's config files, merged in order (e.g. ``zoo/stack_d1.yaml``,
            ``zoo/recipes/cpu.yaml``, ``configs/ablation/full.yaml``).
        overrides: extra ``--section.key=value`` arguments for ``equiform fit``.
        run_dir: the training run's folder (checkpoints, logs, eval JSONs, ``zoo_train.json``).
        root: the zoo folder the entry is written into.
        episodes, workers, max_steps: the evaluation (>= 50 episodes for a card).
        curve_episodes: > 0: also evaluate (clean) every checkpoint the run kept (one per
            validation) on this many episodes: the learning curve (success and progress vs steps).
        redo: run this step and every later one again (``evaluate`` / ``curve`` also discard
            their result files), e.g. after a change of the evaluation code.
    """

    entry: str
    configs: builtins.list[str]
    overrides: builtins.list[str] = field(default_factory=builtins.list)
    run_dir: Path | None = None
    root: Path | None = None
    episodes: int = 50
    workers: int = 1
    max_steps: int | None = None
    latency_repeats: int = 20
    curve_episodes: int = 0
    redo: str | None = None

    def __post_init__(self) -> None:
        self.entry = entry_name(self.entry)
        self.run_dir = Path(self.run_dir or Path("outputs") / "zoo" / self.entry)
        self.root = Path(self.root or zoo_root())

    @property
    def entry_dir(self) -> Path:
        return entry_path(self.entry, self.root)

    @property
    def state_file(self) -> Path:
        return self.run_dir / "zoo_train.json"

    def fit_args(self) -> builtins.list[str]:
        args = [a for c in self.configs for a in ("--config", str(c))]
        return [*args, *self.overrides, f"--trainer.default_root_dir={self.run_dir}"]

    def command(self) -> str:
        parts = ["equiform zoo train", self.entry, *(f"--config {c}" for c in self.configs), *self.overrides]
        return " ".join(parts)


RECIPES_FILE = REPO_ROOT / "zoo" / "recipes" / "entries.yaml"


def recipe_configs(entry: str, recipes: str | Path = RECIPES_FILE) -> builtins.list[str]:
    """The config files of a shipped entry's recipe (``zoo/recipes/entries.yaml``), in merge order.

    Paths are relative to the repository root; they are returned relative to the working directory
    when it is the repository root (the recorded command stays short), else absolute.

    Raises:
        UserInputError: ``entry`` is not in the recipes file (the message lists the entries there).
    """
    entry = entry_name(entry)
    table = _read_yaml(Path(recipes))
    if entry not in table:
        raise UserInputError(f"zoo train {entry}: no recipe for this entry in {str(recipes)!r} (it has: {', '.join(sorted(table))}); "
                             f"pass the recipe's config files with --config")
    configs = [str(c) for c in table[entry]]
    if Path.cwd().resolve() == REPO_ROOT:
        return configs
    return [str(REPO_ROOT / c) for c in configs]


def _equiform(args: Sequence[str]) -> subprocess.CompletedProcess:
    """``equiform ARGS`` in a fresh interpreter (fit owns its process: signals, threads, exit status)."""
    return subprocess.run([sys.executable, "-m", "equiform.cli", *args], text=True, stdout=subprocess.PIPE if "--print_config" in args else None)


def load_state(plan: TrainPlan) -> dict[str, Any]:
    state = json.loads(plan.state_file.read_text()) if plan.state_file.is_file() else {}
    recorded = state.get("recipe")
    recipe = {"configs": [str(c) for c in plan.configs], "overrides": plan.overrides}
    if recorded is not None and recorded != recipe:
        raise UserInputError(
            f"zoo train {plan.entry}: run folder {str(plan.run_dir)!r} was started with {recorded}, not {recipe}; "
            f"pass the same --config files, or another --run-dir for a new run"
        )
    state["recipe"] = recipe
    state.setdefault("steps", {})
    return state


def save_state(plan: TrainPlan, state: Mapping[str, Any]) -> None:
    _write_text(plan.state_file, json.dumps(state, indent=2) + "\n")


def step_config(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Resolve the recipe (``equiform fit --print_config``) into ``run_dir/recipe.yaml``."""
    r = _equiform(["fit", *plan.fit_args(), "--print_config"])
    if r.returncode != 0:
        raise UserInputError(f"zoo train {plan.entry}: the recipe does not parse (`equiform fit {' '.join(plan.fit_args())}` "
                             f"exited with status {r.returncode}; its error is printed above)")
    _write_text(plan.run_dir / "recipe.yaml", r.stdout)
    state["steps"]["config"] = {"done": True}


def _recipe(plan: TrainPlan) -> dict[str, Any]:
    return yaml.safe_load((plan.run_dir / "recipe.yaml").read_text())


def step_data(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Create the recipe's demonstrations (``data.recipe``) unless the store exists."""
    data = _recipe(plan).get("data") or {}
    path = Path(str(data.get("path")))
    record: dict[str, Any] = {"path": str(path), "generated": False}
    if not path.exists():
        if not isinstance(data.get("recipe"), Mapping):
            raise UserInputError(f"zoo train {plan.entry}: data.path {str(path)!r} does not exist and the recipe sets no "
                                 f"data.recipe; generate it (`equiform data generate`) or set that key")
        from lightning.pytorch.cli import instantiate_class

        recipe = instantiate_class((), data["recipe"])
        start = time.perf_counter()
        recipe.create(path)  # as the datamodule's prepare_data does
        record.update(generated=True, **recipe.describe(), wall_s=round(time.perf_counter() - start, 1))
    else:
        from datamodules.store import ZarrEpisodeStore

        store = ZarrEpisodeStore(path)
        record["episodes"] = int(store.num_episodes)
        if "seed" in store.attrs:  # `equiform data generate` records its first seed
            record["generator_seed"] = int(store.attrs["seed"])
    state["steps"]["data"] = {**record, "done": True}


def step_fit(plan: TrainPlan, state: dict[str, Any]) -> None:
    """``equiform fit`` with the recipe, resuming from ``last.ckpt`` (``--ckpt_path auto``); wall time adds up."""
    start = time.perf_counter()
    r = _equiform(["fit", *plan.fit_args(), "--ckpt_path=auto"])
    rec = state["steps"].setdefault("fit", {"wall_s": 0.0})
    rec["wall_s"] = round(rec.get("wall_s", 0.0) + time.perf_counter() - start, 1)
    if r.returncode != 0:
        save_state(plan, state)
        if r.returncode in (130, 143):  # preempted: last.ckpt saved; the next run resumes
            raise SystemExit(r.returncode)
        raise EquiFormError(f"zoo train {plan.entry}: equiform fit exited with status {r.returncode} (its error is above); "
                            f"rerun the same command to resume from {str(plan.run_dir / 'checkpoints' / 'last.ckpt')!r}")
    rec.update(done=True, machine=machine_description(), commit=git_commit())


def step_export(plan: TrainPlan, state: dict[str, Any]) -> None:
    """``last.ckpt`` of the run → the entry folder."""
    fit = state["steps"].get("fit", {})
    data = state["steps"].get("data", {})
    entry = plan.entry_dir
    training = {"command": plan.command(), "wall_s": fit.get("wall_s"), "machine": fit.get("machine"), "commit": fit.get("commit")}
    entry.mkdir(parents=True, exist_ok=True)
    prior = _read_json(entry / METRICS_FILE) if (entry / METRICS_FILE).is_file() else {}
    write_metrics(entry, {**prior, "training": {**prior.get("training", {}), **training},
                          "data": {**prior.get("data", {}), **{k: data[k] for k in ("episodes", "generator_seed") if k in data}}})
    ckpt = plan.run_dir / "checkpoints" / "last.ckpt"
    export(ckpt, entry, run_config=find_run_config(ckpt) or plan.run_dir / "recipe.yaml",
           task=entry_name(plan.entry).split("/")[0])
    state["steps"]["export"] = {"done": True, "sha256": Entry.read(entry).metrics["weights"]["sha256"]}


def step_evaluate(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The three evaluation conditions (:data:`EVAL_CONDITIONS`), each into ``run_dir/eval_<condition>.json``;
    a condition already evaluated on these weights is skipped."""
    from equiform.sim.evaluate import EvalConfig, evaluate

    sha = state["steps"]["export"]["sha256"]
    task = Entry.read(plan.entry_dir).task
    for name, overrides in EVAL_CONDITIONS.items():
        out = plan.run_dir / f"eval_{name}.json"
        if out.is_file() and json.loads(out.read_text()).get("weights_sha256") == sha:
            continue
        cfg = EvalConfig(task=str(task), checkpoint=str(plan.entry_dir), episodes=plan.episodes, workers=plan.workers,
                         max_steps=plan.max_steps, **overrides)  # type: ignore[arg-type]
        result = evaluate(cfg)
        result["weights_sha256"] = sha
        _write_text(out, json.dumps(result, indent=2) + "\n")
    state["steps"]["evaluate"] = {"done": True, "sha256": sha}


_STEP_IN_NAME = re.compile(r"step(\d+)\.ckpt$")


def step_curve(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The learning curve: every kept checkpoint ``*step<N>.ckpt`` of the run evaluated clean on
    ``curve_episodes`` episodes (seeds 100000+), each into ``run_dir/curve_step<N>.json``."""
    from equiform.sim.evaluate import EvalConfig, evaluate

    sha = state["steps"]["export"]["sha256"]
    if plan.curve_episodes <= 0:
        state["steps"]["curve"] = {"done": True, "sha256": sha, "points": []}
        return
    task = str(Entry.read(plan.entry_dir).task)
    found = sorted(((int(m.group(1)), p) for p in (plan.run_dir / "checkpoints").glob("*.ckpt")
                    if (m := _STEP_IN_NAME.search(p.name))), key=lambda x: x[0])
    points = []
    for step, ckpt in found:
        out = plan.run_dir / f"curve_step{step}.json"
        result = json.loads(out.read_text()) if out.is_file() else None
        if result is None or result.get("episodes") != plan.curve_episodes:
            result = evaluate(EvalConfig(task=task, checkpoint=str(ckpt), episodes=plan.curve_episodes,
                                         workers=plan.workers, max_steps=plan.max_steps))
            _write_text(out, json.dumps(result, indent=2) + "\n")
        summary = eval_summary(result)
        points.append({"step": step, **{k: summary[k] for k in ("episodes", "successes", "success_rate", "wilson95", "progress")}})
    state["steps"]["curve"] = {"done": True, "sha256": sha, "points": points}


def step_measure(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Latency at batch 1 and (VN entries) the equivariance error, on a frame of the training store."""
    policy = from_pretrained(plan.entry_dir)
    store = (_recipe(plan).get("data") or {}).get("path")
    obs = store_observation(policy, store)
    state["steps"]["measure"] = {"done": True, "sha256": state["steps"]["export"]["sha256"],
                                 "latency": measure_latency(policy, obs, plan.latency_repeats),
                                 "equivariance_error": measure_equivariance(policy, obs)}


def step_reference(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The backward-compatibility record (:func:`write_reference`) on a frame of the training store."""
    policy = from_pretrained(plan.entry_dir)
    obs = store_observation(policy, (_recipe(plan).get("data") or {}).get("path"))
    write_reference(plan.entry_dir, obs)
    state["steps"]["reference"] = {"done": True, "sha256": state["steps"]["export"]["sha256"]}


def step_card(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Everything measured → ``metrics.json``, then the card."""
    entry = plan.entry_dir
    metrics = _read_json(entry / METRICS_FILE)
    data = dict(metrics.get("data", {}))
    store = Path(str((_recipe(plan).get("data") or {}).get("path")))
    if "generator_seed" not in data and store.exists():  # a store made by `equiform data generate` records its seed
        from datamodules.store import ZarrEpisodeStore

        attrs = ZarrEpisodeStore(store).attrs
        if "seed" in attrs:
            data["generator_seed"] = int(attrs["seed"])
    metrics["data"] = data
    training = dict(metrics.get("training", {}))
    timing = fit_time(plan.run_dir, training.get("steps"))
    if timing is not None:  # from the run's logs: also counts the segments of a resumed fit that were killed
        training["fit_time"] = timing
    metrics["training"] = training
    metrics["eval"] = {name: eval_summary(json.loads((plan.run_dir / f"eval_{name}.json").read_text()))
                       for name in EVAL_CONDITIONS}
    measured = state["steps"]["measure"]
    metrics["latency"], metrics["equivariance_error"] = measured["latency"], measured["equivariance_error"]
    points = state["steps"].get("curve", {}).get("points") or []
    if points:
        metrics["learning_curve"] = points
    else:
        metrics.pop("learning_curve", None)
    write_metrics(entry, metrics)
    write_card(entry, plan.entry)
    state["steps"]["card"] = {"done": True, "sha256": state["steps"]["export"]["sha256"]}


TRAIN_STEPS: tuple[tuple[str, Callable[[TrainPlan, dict[str, Any]], None]], ...] = (
    ("config", step_config), ("data", step_data), ("fit", step_fit), ("export", step_export),
    ("evaluate", step_evaluate), ("curve", step_curve), ("measure", step_measure), ("reference", step_reference), ("card", step_card),
)


def train_entry(plan: TrainPlan, log: Callable[[str], None] = print) -> Path:
    """Run the steps of ``zoo train`` in order, skipping those ``zoo_train.json`` records as done
    (the later steps also re-run when the exported weights changed). Returns the entry folder."""
    if plan.episodes < 1:
        raise UserInputError(f"--episodes must be >= 1 (>= {MIN_CARD_EPISODES} for a card), got {plan.episodes}")
    plan.run_dir.mkdir(parents=True, exist_ok=True)
    state = load_state(plan)
    if plan.redo is not None:
        names = [n for n, _ in TRAIN_STEPS]
        if plan.redo not in names:
            raise UserInputError(f"--redo {plan.redo!r}: not a step of zoo train (steps: {', '.join(names)})")
        for name in names[names.index(plan.redo):]:
            state["steps"].pop(name, None)
            if name == "evaluate":
                for f in plan.run_dir.glob("eval_*.json"):
                    f.unlink()
            if name == "curve":
                for f in plan.run_dir.glob("curve_step*.json"):
                    f.unlink()
    for name, step in TRAIN_STEPS:
        rec = state["steps"].get(name, {})
        current = state["steps"].get("export", {}).get("sha256")
        if rec.get("done") and ("sha256" not in rec or rec["sha256"] == current):
            log(f"zoo train {plan.entry}: {name}: done earlier, skipped")
            continue
        log(f"zoo train {plan.entry}: {name} ...")
        step(plan, state)
        save_state(plan, state)
    return plan.entry_dir


list = list_entries  # noqa: A001  (the issue's spelling: ``equiform.zoo.list()``)

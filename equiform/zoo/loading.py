"""Saving and loading zoo entries: a policy ⇄ an entry folder, and any trained policy by name.

Loading (:func:`from_pretrained`) never unpickles: it verifies the file's hash
(:func:`equiform.io.weights.read_weights`), builds the policy from the entry's ``config.yaml`` and
refuses, naming the entry and what mismatched, a config whose tensors do not fit the weights
(missing, unexpected, shape-mismatched) or that differs from the config the weights were exported
with. :func:`load_trained` is the one call that loads whatever a user names: a zoo entry, a Hub
id, an entry folder, a ``*.safetensors`` file or a Lightning checkpoint.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from safetensors import safe_open

from equiform.errors import CheckpointError, UserInputError
from equiform.io.atomic import write_text_atomically
from equiform.io.entries import (
    CONFIG_FILE,
    HUB_PREFIX,
    METRICS_FILE,
    ZOO_PREFIX,
    Entry,
    entry_name,
    plain,
    read_json,
    resolve,
    task_of_config,
)
from equiform.io.weights import (
    WEIGHTS_FILENAME,
    check_import_paths,
    inference_shapes,
    load_inference_tensors,
    read_weights,
    save_weights,
    tensor_mismatch,
    weights_config,
    weights_file,
    weights_shapes,
)
from equiform.model.policy import EquiFormPolicy
from equiform.zoo.cards import write_card

if TYPE_CHECKING:
    import torch

METRICS_FORMAT_VERSION = 1


def config_differences(a: Any, b: Any, where: str) -> list[str]:
    """Dotted paths where ``a`` (config.yaml) and ``b`` (the weights' config) differ, ``a``'s keys only."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for k in a:
            if k in b:
                out += config_differences(a[k], b[k], f"{where}.{k}")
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
        cfg = plain(dict(config)) if config is not None else {"model": plain(weights_config(file))}
        write_text_atomically(directory / CONFIG_FILE, yaml.safe_dump(cfg, sort_keys=False))
    base = weights_metrics(policy, file)
    old = read_json(directory / METRICS_FILE) if (directory / METRICS_FILE).is_file() else {}
    if old.get("weights", {}).get("sha256") == base["weights"]["sha256"]:
        base = {**old, **base}  # the same weights: what was measured on them still holds
    task = (metrics or {}).get("task") or base.get("task") or task_of_config(Entry.read(directory).config)
    merged = {**base, **(dict(metrics) if metrics else {}), "task": task}
    write_metrics(directory, merged)
    write_card(directory)
    return directory


def weights_metrics(policy: EquiFormPolicy, file: Path) -> dict[str, Any]:
    """The part of ``metrics.json`` that describes the weights themselves."""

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
    write_text_atomically(path, json.dumps(plain(dict(metrics)), indent=2) + "\n")
    return path


def from_pretrained(
    name_or_dir: str | Path,
    map_location: str | torch.device = "cpu",
    allowed_modules: Iterable[str] | None = None,
    root: str | Path | None = None,
) -> EquiFormPolicy:
    """Load an entry (``zoo:<task>/<variant>``, ``hf:...``, a folder or a ``*.safetensors`` file) in eval mode.

    The policy is built from the entry's ``config.yaml`` (its ``model`` section; ``schema`` and
    ``window``, which the datamodule resolves at fit time, and ``EquiFormPolicy.RECORDED_AT_FIT``
    from the weights' own config), with the hash-verified weights. Nothing is unpickled. Raises ``CheckpointError`` naming the entry for a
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
    # what the policy recorded at fit time is null in config.yaml and comes from the weights
    model_config = {k: v for k, v in entry.model_config.items() if not (v is None and k in EquiFormPolicy.RECORDED_AT_FIT)}
    try:
        exported = weights_config(file)
        config = {**exported, **model_config}
        policy = load_weights(file, config=config, allowed_modules=allowed_modules, map_location=map_location)
    except CheckpointError as err:
        if "do not fit" not in str(err):
            raise CheckpointError(f"{source}: {err}") from err
        detail = tensor_mismatch(inference_shapes(EquiFormPolicy.from_config(config)), weights_shapes(file))
        raise CheckpointError(
            f"{source}: {CONFIG_FILE} does not match {WEIGHTS_FILENAME}: {detail or err}; restore the entry's "
            f"{CONFIG_FILE} or export the entry again (`equiform zoo export CKPT DIR`)"
        ) from err
    diffs = config_differences(model_config, exported, "model")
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


def load_weights(
    path: str | Path,
    config: Mapping[str, Any] | None = None,
    allowed_modules: Iterable[str] | None = None,
    expected_sha256: str | None = None,
    map_location: str | torch.device = "cpu",
) -> EquiFormPolicy:
    """Build an ``EquiFormPolicy`` (eval mode) from verified exported weights; nothing is unpickled.

    Args:
        path: a ``model.safetensors`` file or the folder holding one.
        config: the policy config (``model:`` section); default: the config recorded in the file.
        allowed_modules: extra module prefixes the config may import (see the module docstring).
        expected_sha256: see :func:`read_weights`.
        map_location: device of the returned policy.
    """

    tensors, meta = read_weights(path, expected_sha256)
    source = f"weights file {str(weights_file(path))!r}"
    if config is None:
        try:
            config = json.loads(meta["config"])
        except (KeyError, json.JSONDecodeError) as err:
            raise CheckpointError(f"{source}: no readable policy config in the metadata; pass config=...") from err
    check_import_paths(config, source, "config", allowed_modules)
    try:
        policy = EquiFormPolicy.from_config(config)
    except Exception as err:  # jsonargparse / constructor errors
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{source}: its config does not build an EquiFormPolicy ({type(err).__name__}: {first})") from err
    load_inference_tensors(policy, tensors, source)
    return policy.to(map_location).eval()


def load_trained(
    spec: str | Path, allowed_modules: Iterable[str] | None = None, map_location: str | torch.device = "cpu"
) -> tuple[EquiFormPolicy, str | None]:
    """Any trained policy by what a user names it, in eval mode, and the task its entry says it was
    trained on (``None`` where no entry says): ``zoo:<task>/<variant>``, ``hf:<owner>/<repo>``, an
    entry folder (config.yaml checked against the weights), a ``*.safetensors`` file or a Lightning
    checkpoint (:meth:`EquiFormPolicy.load_checkpoint_safely`). Nothing is unpickled.

    Raises:
        UserInputError: a path that does not exist.
        CheckpointError: a file that does not load (the message names it and why).
    """
    text = str(spec)
    path = Path(text)
    named = text.startswith((ZOO_PREFIX, HUB_PREFIX))
    if named or (path.is_dir() and (path / WEIGHTS_FILENAME).is_file()):
        folder = resolve(text)
        return from_pretrained(folder, allowed_modules=allowed_modules, map_location=map_location), Entry.read(folder).task
    if path.suffix == ".safetensors":
        return load_weights(path, allowed_modules=allowed_modules, map_location=map_location), None
    if not path.is_file():
        raise UserInputError(f"{text!r}: no such checkpoint, weights file or entry folder")
    return EquiFormPolicy.load_checkpoint_safely(text, map_location=map_location, allowed_modules=allowed_modules), None

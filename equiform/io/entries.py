"""Entry folders: where they are found by name, and how one is read and checked.

An **entry** is a folder ``<root>/<task>/<variant>/`` (the layout of torchvision's weights and of a
Hugging Face model repository)::

    config.yaml        the complete class_path config it was trained with (model + data + trainer),
                       as LightningCLI writes it into the run directory
    model.safetensors  EMA (inference) weights + normalizer buffers, the policy config as JSON and a
                       SHA-256 content hash (:func:`equiform.io.weights.save_weights`); nothing pickled
    metrics.json       what was measured, machine readable (eval with Wilson intervals, progress,
                       latency, equivariance error, training steps, wall time, machine, commit, data)
    README.md          the model card, generated from metrics.json + config.yaml (:mod:`equiform.zoo.cards`)
    reference.safetensors  a stored observation and the entry's predict_action output on it (seed 0):
                       the backward-compatibility record a later version must reproduce

Names: ``zoo:<task>/<variant>`` is an entry under a zoo folder, searched in this order (:func:`zoo_roots`):
an explicit ``root`` (``--root``), ``$EQUIFORM_ZOO``, ``./zoo`` of the working directory, the ``zoo/``
of the source checkout this package runs from (an editable install or a clone on ``sys.path``);
``hf:<owner>/<repo>[/<folder>][@<rev>]`` downloads an entry from the Hugging Face Hub (optional extra
``hub``); anything else is a folder (or a ``*.safetensors`` file). :func:`resolve` turns a name into a
folder. Nothing here imports torch: ``equiform zoo list`` reads folders only.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from equiform.errors import CheckpointError, UserInputError
from equiform.io.weights import WEIGHTS_FILENAME

REPO_ROOT = Path(__file__).resolve().parents[2]  # the source checkout (or site-packages)
ZOO_ENV = "EQUIFORM_ZOO"
ZOO_PREFIX = "zoo:"
HUB_PREFIX = "hf:"
CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.json"
CARD_FILE = "README.md"
REFERENCE_FILE = "reference.safetensors"  # a stored observation and this entry's actions on it
STAGE_ROLES = ("denoiser", "encoder", "contrastive", "head")
_NAME = re.compile(r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")


def zoo_roots(root: str | Path | None = None) -> list[Path]:
    """The zoo folders an entry is looked for in, in order: ``root`` alone when given; else
    ``$EQUIFORM_ZOO``, ``./zoo`` of the working directory and the source checkout's ``zoo/``, those
    that exist, each once."""
    if root is not None:
        return [Path(root)]
    env = os.environ.get(ZOO_ENV)
    candidates = [Path(env)] if env else []
    candidates += [Path.cwd() / "zoo", REPO_ROOT / "zoo"]
    found: list[Path] = []
    for c in candidates:
        if c.is_dir() and all(c.resolve() != f.resolve() for f in found):
            found.append(c)
    return found


def zoo_root(root: str | Path | None = None) -> Path:
    """The zoo folder that is listed and written to: the first of :func:`zoo_roots`, else
    ``$EQUIFORM_ZOO`` or ``./zoo`` (created by the first entry written)."""
    roots = zoo_roots(root)
    if roots:
        return roots[0]
    return Path(os.environ.get(ZOO_ENV) or Path.cwd() / "zoo")


def entry_path(name: str, root: str | Path | None = None) -> Path:
    """The folder of entry ``name``: in the first of :func:`zoo_roots` that holds it, else where
    it would be written (under :func:`zoo_root`); it may not exist yet."""
    bare = entry_name(name)
    for base in zoo_roots(root):
        if (base / bare).is_dir():
            return base / bare
    return zoo_root(root) / bare


def entry_name(name: str) -> str:
    """``"zoo:stack_d1/full"`` or ``"stack_d1/full"`` → ``"stack_d1/full"`` (checked)."""
    bare = name.removeprefix(ZOO_PREFIX).strip("/")
    if not _NAME.match(bare):
        raise UserInputError(f"zoo entry name {name!r}: expected {ZOO_PREFIX}<task>/<variant> (e.g. zoo:stack_d1/full)")
    return bare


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
        searched = zoo_roots(root)
        known = sorted({e.name for base in searched for e in list_entries(base) if e.has_weights})
        state = f"{str(folder)!r} has no {WEIGHTS_FILENAME} (not trained yet?)" if folder.is_dir() else "not found"
        if searched:
            where = (f"searched {', '.join(repr(str(b)) for b in searched)}; entries with weights there: "
                     f"{', '.join(known) or 'none'}")
        else:
            where = "no zoo folder found (none of $EQUIFORM_ZOO, ./zoo, the source checkout's zoo/ exists)"
        raise CheckpointError(
            f"zoo entry {ZOO_PREFIX}{entry_name(text)}: {state}; {where}; set {ZOO_ENV} to the zoo folder that "
            f"holds it (or pass --root), or train it with `equiform zoo train`"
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


def read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} is not valid YAML ({err})") from err
    if data is not None and not isinstance(data, dict):
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} must be a mapping, got {type(data).__name__}")
    return data or {}


def read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} is not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise CheckpointError(f"zoo entry {str(path.parent)!r}: {path.name} must be a JSON object")
    return data


def stage_name(stage: Any) -> str:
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
        config = read_yaml(path / CONFIG_FILE) if (path / CONFIG_FILE).is_file() else {}
        metrics = read_json(path / METRICS_FILE) if (path / METRICS_FILE).is_file() else {}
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
        return {role: stage_name(self.model_config.get(role)) for role in STAGE_ROLES}


def recipe_args(data: Mapping[str, Any]) -> dict[str, Any]:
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
    if recipe_args(data).get("task"):
        return str(recipe_args(data)["task"])
    if data.get("path"):
        return Path(str(data["path"])).name.removesuffix(".zarr") or None
    return None


def list_entries(root: str | Path | None = None) -> list[Entry]:
    """The entries under :func:`zoo_root` (``root`` when given): folders ``<task>/<variant>/``
    holding a ``config.yaml`` or a ``model.safetensors``, sorted by name. ``equiform.zoo.list()`` is this."""
    base = zoo_root(root)
    if not base.is_dir():
        return []
    found = []
    for folder in sorted(p for p in base.glob("*/*") if p.is_dir()):
        if (folder / CONFIG_FILE).is_file() or (folder / WEIGHTS_FILENAME).is_file():
            found.append(Entry.read(folder, f"{folder.parent.name}/{folder.name}"))
    return found


def plain(data: Any) -> Any:
    """JSON-plain copy (tuples → lists), as the weights metadata stores the config."""
    return json.loads(json.dumps(data))

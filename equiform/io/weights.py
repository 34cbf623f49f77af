"""Safe loading of Lightning checkpoints, and the pickle-free exported-weights format.

Two kinds of file hold a trained policy:

- a **Lightning checkpoint** (``*.ckpt``, what ``equiform fit`` writes): a torch zip file with the
  ``state_dict``, the ``hyper_parameters`` (the ``class_path`` config that rebuilds the policy) and
  the training state. :func:`read_checkpoint` inspects it before Lightning sees it (``EquiFormPolicy.load_checkpoint_safely``): it must be a
  torch file that loads with ``weights_only=True`` (no pickled code), be a Lightning checkpoint of
  an equiform policy, name only importable modules from the allow-list, and hold finite tensors.
  Every refusal is a :class:`~equiform.errors.CheckpointError` naming the file and the reason.
- **exported weights** (``model.safetensors``, what the zoo ships): the inference (EMA) weights
  under ``stages.*`` and the normalizer buffers under ``normalizer.*``, with the policy config as
  JSON and a SHA-256 content hash in the safetensors metadata. :func:`read_weights` recomputes the
  hash and refuses a file whose bytes changed (flipped bits, truncation) before building anything.

Import allow-list: rebuilding a policy from a config imports every module a ``class_path`` (or a
dotted string that names an importable module) points at, and importing runs that module's code.
Only modules under :data:`ALLOWED_MODULE_PREFIXES`, the comma-separated prefixes in the
``EQUIFORM_ALLOWED_MODULES`` environment variable, or an ``allowed_modules`` argument are imported;
anything else is refused before any import happens.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import pickle
import re
import struct
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from equiform.errors import CheckpointError, UserInputError
from equiform.io.atomic import atomic_path
from equiform.version import __version__

if TYPE_CHECKING:
    import torch

# torch is imported by the functions that need it: the zoo's table (`equiform zoo list`) reads only
# WEIGHTS_FILENAME from here.

#: Module prefixes whose code a checkpoint or weights config may import (a prefix ``p`` allows the
#: module ``p`` and everything under ``p.``). Extend it in code, with ``EQUIFORM_ALLOWED_MODULES``
#: (comma-separated) or with the ``allowed_modules`` argument of the loaders.
ALLOWED_MODULE_PREFIXES: list[str] = ["equiform", "datamodules", "torch"]
ALLOWED_MODULES_ENV = "EQUIFORM_ALLOWED_MODULES"
# Lightning's own trusted instantiators (it refuses any other ``_instantiator`` itself).
_LIGHTNING_INSTANTIATORS = frozenset({"lightning.pytorch.cli.instantiate_module", "pytorch_lightning.cli.instantiate_module"})

WEIGHTS_FILENAME = "model.safetensors"
WEIGHTS_FORMAT = "equiform-weights"
WEIGHTS_FORMAT_VERSION = "1"
_HASH_KEY = "sha256"
_DOTTED = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)+$")
_REQUIRED_HPARAMS = ("encoder", "head")  # EquiFormPolicy init args without defaults


# ---------------------------------------------------------------------------------- allow-list
def allowed_module_prefixes(extra: Iterable[str] | None = None) -> tuple[str, ...]:
    """The module prefixes in force: the built-in list, ``$EQUIFORM_ALLOWED_MODULES`` and ``extra``."""
    env = os.environ.get(ALLOWED_MODULES_ENV, "")
    items = [*ALLOWED_MODULE_PREFIXES, *env.split(","), *(extra or ())]
    return tuple(dict.fromkeys(p.strip().rstrip(".") for p in items if p.strip().rstrip(".")))


def _is_allowed(path: str, prefixes: tuple[str, ...]) -> bool:
    return any(path == p or path.startswith(p + ".") for p in prefixes)


def _findable(top_level: str) -> bool:
    """Whether a top-level module of that name could be imported (locating it runs no code)."""
    try:
        return importlib.util.find_spec(top_level) is not None
    except (ImportError, ValueError):  # e.g. a module in sys.modules without a spec: treat as importable
        return True


def import_paths(tree: Any, where: str = "hyper_parameters") -> list[tuple[str, str]]:
    """Every string in ``tree`` that instantiating it could import, as ``(location, dotted path)``.

    That is every ``class_path``/``_class_path`` value and ``_instantiator`` value, and every other
    dotted string (``a.b.C``) whose top-level module exists: jsonargparse resolves a plain string
    given for a class-typed argument as an import path too. ``importlib.util.find_spec`` on a
    top-level name only locates it; it runs no code.
    """
    found: list[tuple[str, str]] = []

    def walk(node: Any, loc: str, key: str | None) -> None:
        if isinstance(node, Mapping):
            for k, v in node.items():
                walk(v, f"{loc}.{k}", str(k))
        elif isinstance(node, (list, tuple)):
            for i, v in enumerate(node):
                walk(v, f"{loc}[{i}]", key)
        elif isinstance(node, str) and _DOTTED.match(node):
            if key in ("class_path", "_class_path", "_instantiator") or _findable(node.split(".")[0]):
                found.append((loc, node))

    walk(tree, where, None)
    return found


def check_import_paths(tree: Any, source: str, where: str = "hyper_parameters", allowed_modules: Iterable[str] | None = None) -> None:
    """Refuse (``CheckpointError``) a config that would import a module outside the allow-list."""
    prefixes = allowed_module_prefixes(allowed_modules)
    for loc, path in import_paths(tree, where):
        if loc.endswith("._instantiator") and path in _LIGHTNING_INSTANTIATORS:
            continue
        if not _is_allowed(path, prefixes):
            raise CheckpointError(
                f"{source}: {loc} = {path!r} names a module outside the import allow-list {list(prefixes)}; "
                f"loading would run that module's code, so nothing was imported. If you trust it, add its "
                f"package to {ALLOWED_MODULES_ENV} (comma-separated) or pass allowed_modules=[...]"
            )


# ---------------------------------------------------------------------------------- checkpoints
def nonfinite_tensors(tensors: Mapping[str, Any]) -> list[str]:
    """Names of the floating-point tensors holding NaN or inf, each with its counts."""
    import torch  # deferred: keeps `equiform --help` and `zoo list` free of torch

    bad = []
    for name, t in tensors.items():
        if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex()):
            n_nan, n_inf = int(torch.isnan(t).sum()), int(torch.isinf(t).sum())
            if n_nan or n_inf:
                bad.append(f"{name} ({n_nan} NaN, {n_inf} inf of {t.numel()})")
    return bad


def _refuse_nonfinite(tensors: Mapping[str, Any], source: str) -> None:
    bad = nonfinite_tensors(tensors)
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise CheckpointError(
            f"{source}: {len(bad)} tensor(s) hold NaN or inf: {', '.join(bad[:5])}{more}; the weights are "
            f"corrupted (a diverged run or a damaged file): use an earlier checkpoint"
        )


def _looks_like_safetensors(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(9)
    return len(head) == 9 and head[8:9] == b"{" and struct.unpack("<Q", head[:8])[0] < path.stat().st_size


def _torch_load(path: Path) -> Any:
    """``torch.load(weights_only=True)`` (memory-mapped when possible) with the failure explained."""
    import torch  # deferred: keeps `equiform --help` and `zoo list` free of torch

    source = f"checkpoint {str(path)!r}"
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "weights only load failed" in reason.lower() or "weights_only" in reason.lower():
            raise CheckpointError(
                f"{source}: holds pickled Python objects that a weights-only load refuses ({reason}); equiform "
                f"checkpoints hold only tensors and plain containers; refusing to unpickle it"
            ) from err
        raise CheckpointError(f"{source}: truncated or not a torch file (unpickling failed: {reason})") from err
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError, KeyError, IndexError) as err:
        hint = ""
        if _looks_like_safetensors(path):
            hint = "; it looks like an exported weights file: load it with equiform.zoo.load_weights"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{source}: truncated or not a torch file ({type(err).__name__}: {first}){hint}") from err


def read_checkpoint(path: str | Path, allowed_modules: Iterable[str] | None = None) -> dict[str, Any]:
    """Inspect a Lightning checkpoint of an ``EquiFormPolicy`` without importing or unpickling code.

    Returns the loaded (memory-mapped, CPU) checkpoint dict. Raises ``CheckpointError`` naming the
    file when it is missing, empty, truncated or not a torch file, holds pickled objects, is not a
    Lightning checkpoint, was not saved from an equiform config, names a module outside the import
    allow-list, or holds non-finite tensors (each named).
    """
    import torch  # deferred: keeps `equiform --help` and `zoo list` free of torch

    path = Path(path)
    source = f"checkpoint {str(path)!r}"
    if not path.is_file():
        raise CheckpointError(f"{source}: no such file")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{source}: empty file (0 bytes), e.g. an interrupted save; use an earlier checkpoint")
    if _looks_like_safetensors(path):  # torch.load would read it as a bare state dict
        raise CheckpointError(
            f"{source}: not a Lightning checkpoint: it looks like an exported weights file (safetensors); "
            f"load it with equiform.zoo.load_weights (or name it *.safetensors for --checkpoint)"
        )
    ckpt = _torch_load(path)
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{source}: not a Lightning checkpoint: the file holds a {type(ckpt).__name__}, not a dict")
    if "state_dict" not in ckpt:
        if ckpt and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
            raise CheckpointError(
                f"{source}: not a Lightning checkpoint: no 'state_dict' (it is a bare state dict of {len(ckpt)} "
                f"tensors, e.g. torch.save(model.state_dict())); save with Trainer.save_checkpoint or equiform fit"
            )
        raise CheckpointError(f"{source}: not a Lightning checkpoint: no 'state_dict' (top-level keys {sorted(map(str, ckpt))})")
    if "pytorch-lightning_version" not in ckpt:
        raise CheckpointError(f"{source}: not a Lightning checkpoint: no 'pytorch-lightning_version' (written by another tool?)")
    state = ckpt["state_dict"]
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{source}: 'state_dict' must map names to tensors; got {type(state).__name__}")
    hparams = ckpt.get("hyper_parameters")
    missing = [k for k in _REQUIRED_HPARAMS if not isinstance(hparams, Mapping) or k not in hparams]
    if missing:
        raise CheckpointError(
            f"{source}: missing hyper_parameters {missing}: not saved by equiform fit (or a policy from "
            f"EquiFormPolicy.from_config), so the policy cannot be rebuilt from the file alone"
        )
    # only the policy's hyper_parameters are instantiated; datamodule_hyper_parameters never are
    check_import_paths(hparams, source, "hyper_parameters", allowed_modules)
    _refuse_nonfinite(state, source)
    return ckpt


# ---------------------------------------------------------------------------------- exported weights
def weights_file(path: str | Path) -> Path:
    """``dir`` → ``dir/model.safetensors``; a ``*.safetensors`` path stays as it is."""
    path = Path(path)
    return path if path.suffix == ".safetensors" or path.is_file() else path / WEIGHTS_FILENAME


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes, read in ``chunk``-byte pieces (a checkpoint need not fit in memory)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def content_sha256(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> str:
    """SHA-256 over the metadata (except the hash) and every tensor's name, dtype, shape and bytes.

    Independent of the file layout, so the same weights and config always give the same hash.
    """
    import torch  # deferred: keeps `equiform --help` and `zoo list` free of torch

    h = hashlib.sha256()
    for key in sorted(k for k in metadata if k != _HASH_KEY):
        h.update(f"meta\0{key}\0{metadata[key]}\0".encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"tensor\0{name}\0{t.dtype}\0{list(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _policy_config(policy: Any) -> dict[str, Any]:
    hp = {k: v for k, v in dict(policy.hparams).items() if not k.startswith("_")}
    if any(k not in hp for k in _REQUIRED_HPARAMS):
        raise UserInputError(
            "save_weights: the policy holds no stage config (build it with EquiFormPolicy.from_config or equiform fit), "
            "or pass config={'encoder': {'class_path': ...}, 'head': {...}, ...}"
        )
    return hp


def inference_tensors(policy: Any) -> dict[str, torch.Tensor]:
    """The tensors an exported entry holds: inference (EMA) stages as ``stages.*``, ``normalizer.*``."""
    out = {f"stages.{k}": v for k, v in policy.inference_stages.state_dict().items()}
    out.update({f"normalizer.{k}": v for k, v in policy.normalizer.state_dict().items()})
    # own, contiguous CPU copies: safetensors refuses tensors that share memory
    return {k: v.detach().cpu().contiguous().clone() for k, v in out.items()}


def inference_shapes(policy: Any) -> dict[str, tuple[int, ...]]:
    """Names and shapes of :func:`inference_tensors` (no copy): what an exported entry of ``policy`` holds."""
    out = {f"stages.{k}": tuple(v.shape) for k, v in policy.stages.state_dict().items()}
    out.update({f"normalizer.{k}": tuple(v.shape) for k, v in policy.normalizer.state_dict().items()})
    return out


def load_inference_tensors(policy: Any, tensors: Mapping[str, torch.Tensor], source: str) -> None:
    """The inverse of :func:`inference_tensors`: ``stages.*`` into the trained and the EMA stages,
    ``normalizer.*`` into the normalizer, strictly. Raises ``CheckpointError`` (naming ``source``)
    for a tensor of another prefix or tensors that do not fit."""
    import torch  # deferred: keeps `equiform --help` and `zoo list` free of torch

    parts: dict[str, dict[str, Any]] = {"stages": {}, "normalizer": {}}
    for name, t in tensors.items():
        prefix, _, rest = name.partition(".")
        if prefix not in parts:
            raise CheckpointError(f"{source}: unexpected tensor {name!r} (expected only 'stages.*' and 'normalizer.*')")
        parts[prefix][rest] = t
    targets = [("stages", policy.stages), ("normalizer", policy.normalizer)]
    if policy.ema_stages is not None:
        targets.append(("stages", policy.ema_stages))
    with torch.no_grad():
        for prefix, module in targets:
            try:
                module.load_state_dict(parts[prefix], strict=True)
            except RuntimeError as err:
                first = " ".join(str(err).split())[:400]
                raise CheckpointError(f"{source}: the {prefix}.* tensors do not fit the policy its config describes ({first})") from err


def save_weights(policy: Any, path: str | Path, config: Mapping[str, Any] | None = None) -> Path:
    """Export ``policy`` as ``model.safetensors`` (into a folder, or to a ``*.safetensors`` path).

    Writes the inference (EMA when enabled) weights and normalizer buffers, the config as JSON and
    the :func:`content_sha256` hash in the metadata; written next to the target, fsynced, then
    renamed (:mod:`equiform.io.atomic`), so an interrupted export never leaves a partial file under
    the final name.

    Returns the path of the written file.
    """

    if not bool(policy.normalizer.fitted):
        raise UserInputError("save_weights: the policy's normalizer is not fitted; train it (equiform fit) before exporting")
    cfg = dict(config) if config is not None else _policy_config(policy)
    try:
        cfg_json = json.dumps(cfg, sort_keys=True)
    except TypeError as err:
        raise UserInputError(f"save_weights: the policy config is not plain JSON data ({err}); pass config=...") from err
    tensors = inference_tensors(policy)
    _refuse_nonfinite(tensors, "save_weights")
    metadata = {
        "format": WEIGHTS_FORMAT,
        "format_version": WEIGHTS_FORMAT_VERSION,
        "equiform_version": __version__,
        "ema": "true" if policy.ema_stages is not None else "false",
        "config": cfg_json,
    }
    metadata[_HASH_KEY] = content_sha256(tensors, metadata)
    from safetensors.torch import (
        save_file,  # deferred: keeps `equiform --help` and `zoo list` free of torch
    )

    target = weights_file(path)
    with atomic_path(target) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return target


def _check_layout(path: Path) -> dict[str, Any]:
    """Parse the safetensors header and check the file size against it (truncation, trailing bytes)."""
    source = f"weights file {str(path)!r}"
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise CheckpointError(f"{source}: truncated ({size} bytes, shorter than the 8-byte safetensors header length)")
        n = struct.unpack("<Q", head)[0]
        if n > size - 8:
            raise CheckpointError(f"{source}: truncated or not a safetensors file: header length {n} but the file has {size} bytes")
        raw = f.read(n)
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{source}: corrupted safetensors header ({err})") from err
    if not isinstance(header, dict):
        raise CheckpointError(f"{source}: corrupted safetensors header (not a JSON object)")
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict) and "data_offsets" in v]
    expected = 8 + n + max(ends, default=0)
    if size < expected:
        raise CheckpointError(f"{source}: truncated: the header describes {expected} bytes, the file has {size}")
    if size > expected:
        raise CheckpointError(f"{source}: {size - expected} unexpected trailing bytes after the tensors (expected {expected} bytes)")
    meta = header.get("__metadata__") or {}
    if meta.get("format") != WEIGHTS_FORMAT:
        raise CheckpointError(f"{source}: not an equiform weights file (metadata format {meta.get('format')!r}, expected {WEIGHTS_FORMAT!r})")
    if meta.get("format_version") != WEIGHTS_FORMAT_VERSION:
        raise CheckpointError(
            f"{source}: weights format version {meta.get('format_version')!r}; this equiform reads {WEIGHTS_FORMAT_VERSION!r}"
        )
    if _HASH_KEY not in meta:
        raise CheckpointError(f"{source}: no {_HASH_KEY!r} content hash in the metadata; refusing unverifiable weights")
    return meta


def read_weights(path: str | Path, expected_sha256: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read and verify an exported weights file; returns ``(tensors, metadata)``.

    Args:
        path: a ``model.safetensors`` file or the folder holding one.
        expected_sha256: optionally, the content hash the caller expects (e.g. from a zoo index);
            checked in addition to the hash recorded in the file.

    Raises ``CheckpointError`` naming the file for a missing, truncated or corrupted file, a hash
    that does not match (expected and actual given), or non-finite tensors.
    """
    from safetensors import (
        SafetensorError,  # deferred: keeps `equiform --help` and `zoo list` free of torch
    )
    from safetensors.torch import (
        load_file,  # deferred: keeps `equiform --help` and `zoo list` free of torch
    )

    file = weights_file(path)
    source = f"weights file {str(file)!r}"
    if not file.is_file():
        raise CheckpointError(f"{source}: no such file")
    meta = _check_layout(file)
    try:
        tensors = load_file(file, device="cpu")
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{source}: corrupted safetensors data ({err})") from err
    actual = content_sha256(tensors, meta)
    if actual != meta[_HASH_KEY]:
        raise CheckpointError(
            f"{source}: content hash mismatch: recorded {meta[_HASH_KEY]}, actual {actual}; the file was changed or "
            f"damaged after export (flipped bits?): download or export it again"
        )
    if expected_sha256 is not None and actual != expected_sha256:
        raise CheckpointError(f"{source}: content hash {actual} is not the expected {expected_sha256}; wrong or altered entry")
    _refuse_nonfinite(tensors, source)
    return tensors, meta


def weights_config(file: Path) -> dict[str, Any]:
    """The policy config recorded in a weights file's metadata (header only; no tensor is read)."""
    from safetensors import (
        safe_open,  # deferred: keeps `equiform --help` and `zoo list` free of torch
    )

    try:
        with safe_open(str(file), framework="pt") as f:
            meta = f.metadata() or {}
        return json.loads(meta["config"])
    except Exception as err:  # a damaged header: read_weights gives the precise reason later
        raise CheckpointError(f"weights file {str(file)!r}: no readable policy config in the metadata ({err})") from err


def weights_shapes(file: Path) -> dict[str, tuple[int, ...]]:
    from safetensors import (
        safe_open,  # deferred: keeps `equiform --help` and `zoo list` free of torch
    )

    with safe_open(str(file), framework="pt") as f:
        return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}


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

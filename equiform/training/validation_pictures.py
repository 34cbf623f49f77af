"""Lightning callback: pictures of one fixed validation sample in TensorBoard at every validation.

Add it with ``--config configs/trainer/pictures.yaml`` or
``--trainer.callbacks+=equiform.training.validation_pictures.ValidationPictures``; the pictures appear in
TensorBoard's Images dashboard under ``pictures/``. Each is a row of three orthographic views
(:mod:`equiform.render.raster`: ``xy`` from above, ``xz`` from -y, ``yz`` from +x; farther points darker):

- ``pictures/cloud_raw``: the observed cloud of the reference observation step (world frame, grey);
- ``pictures/cloud_denoised``: the denoiser's output (blue), on the same scale as the raw cloud;
  only for a policy with a denoiser stage;
- ``pictures/cloud_canonical``: the denoised cloud in the encoder's canonical frame ``R^T (x - c)``
  (orange) with the frame's axes at its origin (x red, y green, z blue); only for a canonicalizing
  encoder (``position_mode == "centroid"``: the VN encoders; DP3's frame is the identity);
- ``pictures/action_chunk``: end-effector positions over the horizon, world frame: demonstrated
  (black) and predicted by the inference (EMA) weights (red); a larger dot marks the first step.

The pictures are made from public parts of :class:`~equiform.model.policy.EquiFormPolicy`
(``denoised_points``, ``inference_stages``, ``reference_index``, ``predict_chunk``), so they show
what validation computes, with a fixed sampling seed (successive pictures differ by the weights only).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import TensorBoardLogger

from equiform.errors import UserInputError
from equiform.model.canonical import points_to_frame
from equiform.model.processor import split_action
from equiform.render import raster
from equiform.render.summaries import add_encoded_image

ORANGE: raster.Color = (210, 120, 0)
VIEW_NAMES = ("xy", "xz", "yz")


class ValidationPictures(Callback):
    """Log the pictures of the module docstring for validation window ``sample_index`` after every
    validation epoch (not the sanity check), on global rank 0, to every TensorBoard logger.

    Args:
        sample_index: the validation window shown: an index into the validation dataset (not a
            position in the loader's order), so it is the same window at every validation.
        panel_size: pixels of each square view (a picture is ``3 * panel_size + 8`` wide).
        seed: seed of the predicted chunk's sampling noise.
    """

    def __init__(self, sample_index: int = 0, panel_size: int = 160, seed: int = 0) -> None:
        if sample_index < 0:
            raise UserInputError(f"ValidationPictures sample_index must be >= 0 (a validation window), got {sample_index}")
        if panel_size < 32:
            raise UserInputError(f"ValidationPictures panel_size must be >= 32 pixels, got {panel_size}")
        self.sample_index = sample_index
        self.panel_size = panel_size
        self.seed = seed

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return

        writers = [lg.experiment for lg in trainer.loggers if isinstance(lg, TensorBoardLogger)]
        if not writers:
            return
        obs, action, raw = self.sample(trainer)
        for name, image in self.pictures(pl_module, obs, action, raw).items():
            png = raster.encode_png(image)  # no Pillow needed (torch's add_image encodes through it)
            for writer in writers:
                add_encoded_image(writer, f"pictures/{name}", png, image.shape[0], image.shape[1], trainer.global_step)

    # ------------------------------------------------------------------ the sample
    def sample(self, trainer: pl.Trainer) -> tuple[dict[str, torch.Tensor], torch.Tensor, np.ndarray]:
        """:func:`validation_window` ``sample_index`` of the trainer's (first) validation loader."""
        loaders = trainer.val_dataloaders
        loader = loaders[0] if isinstance(loaders, (list, tuple)) else loaders
        return validation_window(getattr(loader, "dataset", None), self.sample_index)

    # ------------------------------------------------------------------ the pictures
    @torch.no_grad()
    def pictures(self, policy: Any, obs: Mapping[str, Any], action: torch.Tensor, raw: np.ndarray) -> dict[str, np.ndarray]:
        """``(H, W, 3)`` uint8 pictures by name (module docstring) of one window: obs roles ``(To, ...)``,
        world action ``(H, D)``, raw clouds ``(To, N, 3)``."""
        param = next(policy.parameters())
        batch = {k: _batched(v, param) for k, v in obs.items()}
        stages, ref = policy.inference_stages, policy.reference_index
        with torch.autocast(device_type=param.device.type, enabled=False):
            points = policy.denoised_points(stages, batch)
            frame = stages.encoder.frame(points, ref)
            canonical = points_to_frame(frame.rotation, frame.translation, points[:, ref])[0]
            chunk = policy.predict_chunk(batch, torch.Generator(device=param.device).manual_seed(self.seed))[0]
        raw_ref = raw[ref]
        out = {"cloud_raw": self._cloud(raw_ref, raster.Bounds.around(raw_ref), raster.GREY)}
        if stages.denoiser is not None:
            out["cloud_denoised"] = self._cloud(_numpy(points[0, ref]), raster.Bounds.around(raw_ref), raster.BLUE)
        if stages.encoder.position_mode == "centroid":
            out["cloud_canonical"] = self._canonical(_numpy(canonical))
        layout = policy.schema.action_layout
        predicted = _numpy(split_action(chunk[None].double(), layout)[0][0])  # (H, A, 3)
        demonstrated = _numpy(split_action(action[None].double(), layout)[0][0])
        out["action_chunk"] = self._chunks(demonstrated, predicted)
        return out

    def _row(self, panels: list[raster.Panel]) -> np.ndarray:
        for p in panels:
            p.border()
        return raster.grid([[p.image for p in panels]])

    def _cloud(self, xyz: np.ndarray, bounds: raster.Bounds, color: raster.Color) -> np.ndarray:
        panels = raster.views(bounds, self.panel_size, VIEW_NAMES)
        for p in panels:
            p.points(xyz, color)
        return self._row(panels)

    def _canonical(self, xyz: np.ndarray) -> np.ndarray:
        bounds = raster.Bounds.around(xyz, np.zeros((1, 3)))
        panels = raster.views(bounds, self.panel_size, VIEW_NAMES)
        axis = 0.4 * bounds.half
        for p in panels:
            p.points(xyz, ORANGE)
            for i, color in enumerate((raster.RED, raster.GREEN, raster.BLUE)):
                p.polyline(np.stack([np.zeros(3), axis * np.eye(3)[i]]), color, radius=1)
        return self._row(panels)

    def _chunks(self, demonstrated: np.ndarray, predicted: np.ndarray) -> np.ndarray:
        panels = raster.views(raster.Bounds.around(demonstrated, predicted, margin=0.2), self.panel_size, VIEW_NAMES)
        for p in panels:
            for positions, color in ((demonstrated, raster.BLACK), (predicted, raster.RED)):
                for arm in range(positions.shape[1]):
                    path = positions[:, arm]
                    p.polyline(path, color)
                    p.points(path, color, radius=1, shade=False)
                    p.points(path[:1], color, radius=3, shade=False)
        return self._row(panels)


def validation_window(dataset: Any, index: int) -> tuple[dict[str, torch.Tensor], torch.Tensor, np.ndarray]:
    """Window ``index`` of a validation dataset: its obs roles ``(To, ...)``, action ``(H, D)`` and the raw
    cloud of every observation step ``(To, N, 3)``, read from the store when the dataset serves cached
    denoised clouds (an empty ``point_cloud`` placeholder, :class:`datamodules.EpisodeDataset`).

    Raises:
        TypeError: the dataset is not indexable (an iterable dataset).
        UserInputError: ``index`` is not a window of the dataset.
    """
    if dataset is None or not hasattr(dataset, "__getitem__") or not hasattr(dataset, "__len__"):
        raise TypeError(f"ValidationPictures needs a validation loader over an indexable dataset, got {type(dataset).__name__}")
    n = len(dataset)
    if index >= n:
        raise UserInputError(f"ValidationPictures sample_index {index} is outside the validation set ({n} windows); "
                             f"set trainer.callbacks[...].init_args.sample_index below {n}")
    item = dataset[index]
    obs, action = dict(item["obs"]), torch.as_tensor(item["action"])
    raw = np.asarray(obs["point_cloud"], dtype=np.float64)[..., :3]
    if raw.shape[-2] == 0 and all(hasattr(dataset, a) for a in ("store", "sampler", "schema")):
        key = dataset.schema.point_cloud.key
        raw = np.asarray(dataset.sampler.sample(dataset.store, index, [key], [])[key], dtype=np.float64)[..., :3]
    return obs, action, raw


def _batched(value: Any, param: torch.Tensor) -> torch.Tensor:
    """One sample's tensor → a batch of one on the parameters' device (floats in their dtype)."""
    x = torch.as_tensor(value)
    return (x.to(param.device, param.dtype) if x.is_floating_point() else x.to(param.device))[None]


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()

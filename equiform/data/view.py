"""``equiform data view STORE --out frames.png``: a PNG of a few frames of an episode store.

One row per frame (``--frames`` steps evenly spaced over the episode, first and last included),
three orthographic views per row (:mod:`equiform.render.raster`: ``xy`` from above, ``xz`` from -y,
``yz`` from +x; farther points darker). Each view shows the frame's point cloud (in its stored
colours when the cloud has rgb channels, else grey), the whole episode's end-effector path (light
blue) and the frame's end-effector position (blue square outlined in black). Every panel has the same scale, so the rows
can be compared.

With ``--augment FIT.yaml`` every frame gets a second row: the same cloud through the config's
training augmentation (``model.augmentation``, :class:`~equiform.stages.augmentation.CloudAugmentation`)
at full strength, with the outliers and insertions in red (the other points are stored ones,
jittered, minus the cropped region and the dropout): what a training step can see instead of the
stored frame.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datamodules.store import ZarrEpisodeStore
from equiform.errors import UserInputError
from equiform.model.schema import Schema, get_schema
from equiform.render import raster

PATH_COLOR: raster.Color = (150, 180, 240)
NEW_POINT_COLOR: raster.Color = (220, 40, 40)
VIEW_NAMES = ("xy", "xz", "yz")


@dataclass(frozen=True)
class StoreView:
    """What :func:`view_store` drew."""

    out: Path
    episode: int
    steps: tuple[int, ...]  # steps within the episode, one row each
    width: int
    height: int
    augmented: bool = False

    def summary(self) -> str:
        rows = "steps, each then augmented (red: outliers and insertions)" if self.augmented else "steps"
        return (f"{self.out}: episode {self.episode}, steps {list(self.steps)} ({self.width}x{self.height} px); "
                f"rows: {rows}, columns: views {', '.join(VIEW_NAMES)} (xy from above, xz from -y, yz from +x); "
                f"blue: end effector")


def frame_steps(length: int, frames: int) -> np.ndarray:
    """``frames`` steps evenly spaced over ``[0, length)``, first and last included."""
    return np.unique(np.rint(np.linspace(0, length - 1, frames)).astype(np.int64))


def cloud_colors(cloud: np.ndarray) -> np.ndarray | raster.Color:
    """Per-point colours ``(N, 3)`` 0..255 from the rgb channels of an ``(N, 6)`` cloud (stored as 0..1
    or 0..255), else grey."""
    if cloud.shape[-1] < 6:
        return raster.GREY
    rgb = np.nan_to_num(np.asarray(cloud[:, 3:6], dtype=np.float64))
    scale = 255.0 if rgb.size and rgb.max() <= 1.0 else 1.0
    return np.clip(rgb * scale, 0, 255)


def view_store(store_path: str | os.PathLike[str], out: str | os.PathLike[str], episode: int = 0, frames: int = 4,
               schema: str | Schema = "mimicgen", panel_size: int = 192, augmentation: Any | None = None) -> StoreView:
    """Draw ``frames`` frames of ``episode`` of the store at ``store_path`` into the PNG ``out`` (module docstring).

    Raises:
        UserInputError: ``out`` not a ``.png`` in an existing folder, ``episode`` or ``frames`` out of
            range (the message names the flag, the store and the valid range).
        DatasetError / DatasetNotFoundError: no such store, or it lacks the schema's keys.
    """

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise UserInputError(f"--out {str(out)!r}: expected a .png file name, got suffix {out.suffix!r}")
    if not out.parent.resolve().is_dir():
        raise UserInputError(f"--out {str(out)!r}: folder {str(out.parent)!r} does not exist; create it or pass another path")
    if frames < 1:
        raise UserInputError(f"--frames must be >= 1 (rows of the picture), got {frames}")
    try:
        sch = get_schema(schema)
    except ValueError as err:
        raise UserInputError(f"--schema {schema!r}: {err}") from err
    cloud_key = sch.point_cloud.key
    eef_fields = [arm.eef_pos for arm in sch.arms]
    store = ZarrEpisodeStore(store_path, keys=[cloud_key, *dict.fromkeys(f.key for f in eef_fields)])
    if not 0 <= episode < store.num_episodes:
        raise UserInputError(f"--episode {episode}: {str(store_path)!r} has {store.num_episodes} episodes "
                             f"(valid: 0..{store.num_episodes - 1})")
    start, stop = store.episode_range(episode)
    length = stop - start
    if frames > length:
        raise UserInputError(f"--frames {frames}: episode {episode} of {str(store_path)!r} has only {length} steps; "
                             f"pass --frames {length} or fewer")
    steps = frame_steps(length, frames)
    # every arm's positions (T, A, 3) over the whole episode: the path, and the dot of each frame
    eef = np.stack([store.read(f.key, start, stop)[:, slice(f.start, f.stop)][:, :3] for f in eef_fields], axis=1)
    if sch.planar:  # (x, y) on the plane z = 0
        eef = np.concatenate([eef, np.zeros_like(eef[..., :1])], axis=-1)
    clouds = [store.read(cloud_key, start + int(s), start + int(s) + 1)[0] for s in steps]
    for s, cloud in zip(steps, clouds):
        if cloud.ndim != 2 or cloud.shape[1] < 3:
            raise UserInputError(f"{str(store_path)!r}: 'data/{cloud_key}' step {start + int(s)} has shape {cloud.shape}; "
                                 f"expected (N, 3) or (N, 6) points")
    shown: list[tuple[int, np.ndarray, Any]] = [(int(s), c, cloud_colors(c)) for s, c in zip(steps, clouds)]
    if augmentation is not None:
        shown = [row for s, c in zip(steps, clouds) for row in
                 ((int(s), c, cloud_colors(c)), (int(s), *augmented_view(augmentation, c, start + int(s))))]
    bounds = raster.Bounds.around(eef, *(c[:, :3] for _, c, _ in shown))
    rows = []
    for s, cloud, colors in shown:
        panels = raster.views(bounds, panel_size, VIEW_NAMES)
        for p in panels:
            p.points(cloud[:, :3], colors)
            for arm in range(eef.shape[1]):
                p.polyline(eef[:, arm], PATH_COLOR)
                p.points(eef[int(s), arm][None], raster.BLACK, radius=4, shade=False)  # outlined: visible on any cloud
                p.points(eef[int(s), arm][None], raster.BLUE, radius=3, shade=False)
            p.border()
        rows.append([p.image for p in panels])
    image = raster.grid(rows)
    raster.write_png(image, out)
    return StoreView(out, episode, tuple(int(s) for s in steps), image.shape[1], image.shape[0], augmentation is not None)


def augmented_view(augmentation: Any, cloud: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Stored frame ``frame``'s cloud ``(N, 3+)`` through ``augmentation`` at full strength (its cached
    variant 0's draw) and per-point colours: red for outliers and insertions, grey for the rest."""

    xyz = torch.as_tensor(np.asarray(cloud[:, :3], dtype=np.float32))[None]
    draw = augmentation.seeded_draw(np.array([[frame, 0]]), xyz.shape[1])
    draw = dataclasses.replace(draw, strength=torch.ones_like(draw.strength))  # full strength
    out = augmentation.apply(xyz, draw)[0].numpy()
    new = augmentation.replaced(draw)[0].numpy()
    colors = np.where(new[:, None], np.array(NEW_POINT_COLOR, dtype=np.float64), np.array(raster.GREY, dtype=np.float64))
    return out, colors

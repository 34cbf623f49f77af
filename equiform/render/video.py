"""Videos: H.264 mp4 files (browsers play them) and animated GIFs (TensorBoard plays them).

Every path of the project that writes a video goes through :func:`write_video`: ``equiform eval
--video`` and the rollout of :class:`equiform.evaluation.callback.SimEvalCallback`. It encodes with the
ffmpeg binary that ``imageio-ffmpeg`` ships (in the ``sim`` and ``dev`` extras; no system ffmpeg
needed) as H.264 (libx264) in yuv420p, the profile every browser plays (OpenCV's ``mp4v``, MPEG-4
Part 2, plays in none), with ``+faststart`` so playback starts before the whole file is loaded.
yuv420p halves the colour resolution, so it needs even frame sizes: an odd width or height is padded
by repeating the last column or row.

:func:`encode_gif` is the in-memory GIF that TensorBoard's image dashboard animates (what torch's
``SummaryWriter.add_video`` would write, without its ``moviepy.editor`` dependency, gone in moviepy 2).
"""

from __future__ import annotations

import importlib.util
import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from equiform.errors import UserInputError
from equiform.io.atomic import atomic_path
from equiform.render.summaries import add_encoded_image

VIDEO_CODEC = "libx264"
VIDEO_PIXEL_FORMAT = "yuv420p"


def check_frames(frames: Sequence[np.ndarray], what: str = "video") -> np.ndarray:
    """Frames ``(H, W, 3)`` uint8, all the same size → one ``(T, H, W, 3)`` array; else a ValueError naming ``what``."""
    if len(frames) == 0:
        raise ValueError(f"{what}: no frames to write")
    first = np.asarray(frames[0])
    for i, frame in enumerate(frames):
        f = np.asarray(frame)
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8 or 0 in f.shape:
            raise ValueError(f"{what}: frame {i} must be a non-empty (H, W, 3) uint8 RGB image, got {f.shape} {f.dtype}")
        if f.shape != first.shape:
            raise ValueError(f"{what}: frame {i} is {f.shape}, frame 0 is {first.shape}; every frame needs the same size")
    return np.stack([np.asarray(f) for f in frames])


def even_size(frames: np.ndarray) -> np.ndarray:
    """``(T, H, W, 3)`` → the same with even ``H`` and ``W`` (the last row / column repeated where odd)."""
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if not (pad_h or pad_w):
        return frames
    return np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")


def check_video_writer(what: str = "video") -> None:
    """Raise a UserInputError naming ``what`` when ``imageio-ffmpeg`` (the mp4 encoder) is not installed,
    so a command can refuse ``--video`` before minutes of simulation."""

    if importlib.util.find_spec("imageio_ffmpeg") is None:

        raise UserInputError(f"{what}: writing an mp4 needs imageio-ffmpeg (it ships its own ffmpeg); "
                             "pip install imageio-ffmpeg, or pip install -e '.[sim]'")


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 20.0) -> Path:
    """Frames ``(H, W, 3)`` uint8 RGB → an H.264 / yuv420p mp4 at ``path`` (module docstring).

    Written atomically (:mod:`equiform.io.atomic`): a failed or killed encode never leaves a
    truncated video under the final name. Returns ``path``.

    Raises:
        ValueError: no frames, frames of different sizes or not uint8 RGB, ``fps <= 0``.
        ImportError: ``imageio-ffmpeg`` is not installed (``pip install imageio-ffmpeg``, in the sim extra).
    """
    video = even_size(check_frames(frames, f"video {str(path)!r}"))
    if not fps > 0:
        raise ValueError(f"video {str(path)!r}: fps must be > 0, got {fps}")
    try:
        import imageio_ffmpeg  # deferred: optional dependency (imageio-ffmpeg / Pillow)
    except ImportError as err:
        raise ImportError("writing an mp4 needs imageio-ffmpeg (it ships its own ffmpeg): "
                          "pip install imageio-ffmpeg, or pip install -e '.[sim]'") from err
    path = Path(path)
    h, w = video.shape[1:3]
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (w, h), pix_fmt_in="rgb24", pix_fmt_out=VIDEO_PIXEL_FORMAT, fps=fps, codec=VIDEO_CODEC,
            macro_block_size=1,  # the size is already even; imageio's default (16) would rescale the frames
            output_params=["-movflags", "+faststart", "-f", "mp4"],  # the container is explicit: tmp has no .mp4 suffix
        )
        try:
            writer.send(None)  # start ffmpeg
            for frame in video:
                writer.send(np.ascontiguousarray(frame))
        finally:
            writer.close()  # waits for ffmpeg to finish the file
    return path


def encode_gif(frames: Sequence[np.ndarray], fps: float = 10.0) -> bytes:
    """Frames ``(H, W, 3)`` uint8 RGB → an animated GIF (looping; one adaptive 256-colour palette per
    frame) as bytes. GIF delays are in hundredths of a second, so ``fps`` is rounded to that; Pillow
    merges identical consecutive frames into one longer frame (the timing stays the same).

    Needs Pillow (a robosuite dependency, so installed with the sim extra)."""
    video = check_frames(frames, "gif")
    if not fps > 0:
        raise ValueError(f"gif: fps must be > 0, got {fps}")
    from PIL import Image  # deferred: optional dependency (imageio-ffmpeg / Pillow)

    images = [Image.fromarray(np.ascontiguousarray(f)) for f in video]  # (H, W, 3) uint8: RGB
    out = io.BytesIO()
    delay_ms = 10 * max(1, round(100.0 / fps))
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=delay_ms, loop=0)
    return out.getvalue()


def downsample(frames: np.ndarray, every: int = 1, factor: int = 1) -> np.ndarray:
    """Every ``every``-th frame of ``(T, H, W, 3)`` uint8, each shrunk by ``factor`` (block mean; the
    size is first cropped to a multiple of ``factor``)."""
    if every < 1 or factor < 1:
        raise ValueError(f"downsample: every and factor must be >= 1, got every={every}, factor={factor}")
    kept = np.asarray(frames)[::every]
    if factor == 1:
        return kept
    t, h, w, c = kept.shape
    h, w = h - h % factor, w - w % factor
    blocks = kept[:, :h, :w].reshape(t, h // factor, factor, w // factor, factor, c).astype(np.float32)
    return np.rint(blocks.mean(axis=(2, 4))).astype(np.uint8)


def add_gif_summary(writer: object, tag: str, frames: Sequence[np.ndarray], step: int, fps: float = 10.0) -> None:
    """Log ``frames`` to a TensorBoard ``SummaryWriter`` (torch's) as one image summary holding an
    animated GIF (:func:`encode_gif`): the summary torch's ``add_video`` writes, which TensorBoard's
    Images dashboard plays, encoded without moviepy (:func:`equiform.render.summaries.add_encoded_image`)."""

    video = check_frames(frames, f"gif summary {tag!r}")
    add_encoded_image(writer, tag, encode_gif(video, fps), video.shape[1], video.shape[2], step)

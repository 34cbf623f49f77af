"""TensorBoard image summaries from already-encoded images (PNG, animated GIF).

torch's ``SummaryWriter.add_image`` encodes through Pillow and ``add_video`` through
``moviepy.editor`` (gone in moviepy 2); the pictures of this project are encoded by
:func:`equiform.render.raster.encode_png` and :func:`equiform.render.video.encode_gif`, and written here as the
same ``Summary.Image`` protos those methods write, so TensorBoard's Images dashboard shows them (and
plays a GIF). The summary goes into the writer's own event file through ``_get_file_writer()``, as
torch's ``add_image`` / ``add_video`` do.
"""

from __future__ import annotations

from typing import Any


def add_encoded_image(writer: Any, tag: str, encoded: bytes, height: int, width: int, step: int) -> None:
    """Log one encoded RGB image (PNG or GIF bytes) of ``height`` x ``width`` pixels under ``tag`` at ``step``
    to a torch ``SummaryWriter`` (what Lightning's ``TensorBoardLogger.experiment`` is)."""
    from tensorboard.compat.proto.summary_pb2 import (
        Summary,  # deferred: tensorboard's import is slow; only log readers and writers need it
    )

    if not hasattr(writer, "_get_file_writer"):
        raise TypeError(f"add_encoded_image needs a torch.utils.tensorboard SummaryWriter, got {type(writer).__name__}")
    image = Summary.Image(height=int(height), width=int(width), colorspace=3, encoded_image_string=encoded)
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

"""The names of the simulator's point-cloud backends (:mod:`equiform.sim.pointcloud` implements
them), importable without MuJoCo so that configurations can be checked on the core install."""

from __future__ import annotations

from equiform.errors import UserInputError

#: ``"raycast"``: CPU rays against the collision geoms (no GL); ``"render"``: GL depth images
CLOUD_BACKENDS: tuple[str, ...] = ("raycast", "render")
#: ``generate``'s and ``eval``'s backend unless ``--cloud-backend`` names another
DEFAULT_CLOUD_BACKEND = "raycast"


def check_cloud_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`CLOUD_BACKENDS`, else a ``UserInputError`` listing them."""
    if backend not in CLOUD_BACKENDS:
        raise UserInputError(f"cloud_backend (--cloud-backend) must be one of {list(CLOUD_BACKENDS)}, got {backend!r}")
    return backend

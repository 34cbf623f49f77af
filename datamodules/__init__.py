"""Episode stores (diffusion_policy / DP3 zarr layout) and the Lightning datamodule over them.

The names below are imported on first use (PEP 562): ``datamodules.store`` and
``datamodules.info`` (zarr and numpy only, what ``equiform data info`` needs) do not pull in
torch and Lightning through this package.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from equiform.lazy import lazy_exports

if TYPE_CHECKING:
    from datamodules.episode_datamodule import EpisodeDataModule, EpisodeDataset
    from datamodules.info import print_store_info, store_info
    from datamodules.memory_store import InMemoryEpisodeStore
    from datamodules.recipe import DatasetRecipe
    from datamodules.sampler import SequenceSampler
    from datamodules.store import ZarrEpisodeStore
    from datamodules.store_writer import EpisodeStoreWriter

__all__ = [
    "DatasetRecipe",
    "EpisodeDataModule",
    "EpisodeDataset",
    "EpisodeStoreWriter",
    "InMemoryEpisodeStore",
    "SequenceSampler",
    "ZarrEpisodeStore",
    "print_store_info",
    "store_info",
]

# public name -> the module that defines it
_LAZY = {
    "DatasetRecipe": "datamodules.recipe",
    "EpisodeDataModule": "datamodules.episode_datamodule",
    "EpisodeDataset": "datamodules.episode_datamodule",
    "EpisodeStoreWriter": "datamodules.store_writer",
    "InMemoryEpisodeStore": "datamodules.memory_store",
    "SequenceSampler": "datamodules.sampler",
    "ZarrEpisodeStore": "datamodules.store",
    "print_store_info": "datamodules.info",
    "store_info": "datamodules.info",
}


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__)

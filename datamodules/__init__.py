"""Episode stores (diffusion_policy / DP3 zarr layout) and the Lightning datamodule over them."""

from datamodules.episode_datamodule import EpisodeDataModule, EpisodeDataset
from datamodules.info import print_store_info, store_info
from datamodules.recipe import DatasetRecipe
from datamodules.sampler import SequenceSampler
from datamodules.store import EpisodeStoreWriter, InMemoryEpisodeStore, ZarrEpisodeStore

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

from equiform.stages.heads.base import ActionHead
from equiform.stages.heads.ddim import DDIMHead
from equiform.stages.heads.ddpm import DDPMHead
from equiform.stages.heads.diffusion import DiffusionHead
from equiform.stages.heads.flow_matching import FlowMatchingHead

__all__ = ["ActionHead", "DDIMHead", "DDPMHead", "DiffusionHead", "FlowMatchingHead"]

from equiform.stages.heads.base import ActionHead
from equiform.stages.heads.ddim import DDIMHead

__all__ = ["ActionHead", "DDIMHead"]

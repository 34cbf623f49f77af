"""The four swappable stages: denoiser, encoder, contrastive (training only), action head."""

from equiform.stages.denoisers import FarthestPointSampler
from equiform.stages.encoders import MLPPointEncoder, PointEncoder
from equiform.stages.heads import ActionHead, DDIMHead
from equiform.stages.unet import ConditionalUnet1D

__all__ = ["ActionHead", "ConditionalUnet1D", "DDIMHead", "FarthestPointSampler", "MLPPointEncoder", "PointEncoder"]

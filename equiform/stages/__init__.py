"""The four swappable stages: denoiser, encoder, contrastive (training only), action head; and the
training-only observation augmentation."""

from equiform.stages.augmentation import AugmentationDraw, CloudAugmentation
from equiform.stages.contrastive import EquivariantContrastive
from equiform.stages.denoisers import FarthestPointSampler, GeometricDenoiser
from equiform.stages.encoders import (
    EquivariantEncoder,
    Frame,
    LocalAggregationEncoder,
    MLPPointEncoder,
    PaperVNCanonicalEncoder,
    PointEncoder,
    VNCanonicalEncoder,
)
from equiform.stages.heads import ActionHead, DDIMHead, DDPMHead, FlowMatchingHead
from equiform.stages.unet import ConditionalUnet1D

__all__ = [
    "ActionHead",
    "AugmentationDraw",
    "CloudAugmentation",
    "ConditionalUnet1D",
    "DDIMHead",
    "EquivariantEncoder",
    "DDPMHead",
    "EquivariantContrastive",
    "FarthestPointSampler",
    "GeometricDenoiser",
    "FlowMatchingHead",
    "Frame",
    "LocalAggregationEncoder",
    "MLPPointEncoder",
    "PointEncoder",
    "PaperVNCanonicalEncoder",
    "VNCanonicalEncoder",
]

"""Online map model: ResNet backbone, FPN neck, LSS view transform, MapTRv2 decoder and heads.

Importing the package registers the `model` config group (mapping.model.config).
"""

from mapping.model.config import BackboneConfig, DecoderConfig, ModelConfig, NeckConfig, ViewTransformConfig
from mapping.model.model import NUM_MAP_CLASSES, MapModel, MapOutputs
from mapping.model.view_transform import DepthBins

__all__ = [
    "BackboneConfig",
    "DecoderConfig",
    "DepthBins",
    "MapModel",
    "MapOutputs",
    "ModelConfig",
    "NUM_MAP_CLASSES",
    "NeckConfig",
    "ViewTransformConfig",
]

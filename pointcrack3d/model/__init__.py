"""The PointConv segmentation network (paper §III-B), its layers, neighbour operations and the
model file that carries it with everything needed to run it."""

from pointcrack3d.model.file import ModelBundle, default_model_path, load_model, save_model
from pointcrack3d.model.layers import PointConv, PointDeconv
from pointcrack3d.model.segnet import PointConvSegNet, feature_channels, level_sizes

__all__ = [
    "ModelBundle",
    "PointConv",
    "PointConvSegNet",
    "PointDeconv",
    "default_model_path",
    "feature_channels",
    "level_sizes",
    "load_model",
    "save_model",
]

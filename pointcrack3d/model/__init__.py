"""The PointConv segmentation network (paper §III-B), its layers and neighbour operations."""

from pointcrack3d.model.layers import PointConv, PointDeconv
from pointcrack3d.model.segnet import PointConvSegNet, feature_channels, level_sizes

__all__ = ["PointConv", "PointConvSegNet", "PointDeconv", "feature_channels", "level_sizes"]

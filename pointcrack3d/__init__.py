"""PointCrack3D: crack detection, counting and measurement in coloured LIDAR scans of rock."""

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.errors import BadInputError, PointCrackError

__version__ = "0.1.0"

__all__ = ["BadInputError", "PointCloud", "PointCrackError", "__version__", "concatenate"]

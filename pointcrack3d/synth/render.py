"""Pictures of simulated scenes: a panorama from the first scanner, coloured by label."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pointcrack3d.cloud import PointCloud

if TYPE_CHECKING:
    from pointcrack3d.synth.scene import Scene


def panorama(
    cloud: PointCloud, position: np.ndarray, width: int = 1600, values: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Render ``cloud`` as seen from ``position``: an azimuth x elevation image, nearest point wins.

    Args:
        cloud: Points with rgb (or pass ``values``, (N, C) float, to render instead).
        position: Viewpoint, (3,) in the cloud's coordinates.
        width: Largest image width in pixels (fewer when points are sparser than pixels);
            the height follows the angular extent.
        values: Per-point values to draw, (N, C); default the rgb as 0..1.

    Returns:
        Image (H, W, C) float and a mask (H, W) of pixels that received a point.
    """
    from scipy.ndimage import distance_transform_edt

    rel = cloud.xyz - np.asarray(position, dtype=np.float64)
    rng_ = np.linalg.norm(rel, axis=1)
    el = np.arcsin(np.clip(rel[:, 2] / np.maximum(rng_, 1e-12), -1, 1))
    mean_dir = rel.mean(axis=0)
    az_c = math.atan2(mean_dir[1], mean_dir[0])
    az = -((np.arctan2(rel[:, 1], rel[:, 0]) - az_c + np.pi) % (2 * np.pi) - np.pi)
    lo_a, hi_a = np.quantile(az, [0.001, 0.999])
    lo_e, hi_e = np.quantile(el, [0.001, 0.999])
    # about one pixel per point, so the picture has no holes between scan lines
    dense = math.sqrt(len(cloud) * 0.8 * (hi_a - lo_a) / max(hi_e - lo_e, 1e-9))
    width = int(max(16, min(width, dense)))
    scale = (width - 1) / max(hi_a - lo_a, 1e-9)
    height = max(2, int((hi_e - lo_e) * scale) + 1)
    px = np.clip(((az - lo_a) * scale).astype(np.int64), 0, width - 1)
    py = np.clip(((hi_e - el) * scale).astype(np.int64), 0, height - 1)
    vals = cloud.rgb / 255.0 if values is None else np.asarray(values, dtype=np.float64)
    order = np.argsort(-rng_, kind="stable")  # far first; near points overwrite
    image = np.zeros((height, width, vals.shape[1]))
    filled = np.zeros((height, width), dtype=bool)
    image[py[order], px[order]] = vals[order]
    filled[py, px] = True
    dist, (iy, ix) = distance_transform_edt(~filled, return_indices=True)
    near = dist <= 2.0
    image = np.where(near[..., None], image[iy, ix], 1.0)
    return image, near


def render_scene(
    scene: Scene,
    path: str | Path,
    *,
    width: int = 1400,
    max_points: int = 3_000_000,
    seed: int = 0,
    overwrite: bool = True,
) -> Path:
    """Write a PNG of ``scene`` seen from its first scanner: colour above, true cracks below.

    Large scenes are drawn from a random subsample of ``max_points`` points.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pointcrack3d.io.atomic import atomic_path

    cloud = scene.cloud
    if len(cloud) > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(len(cloud), max_points, replace=False))
        cloud = cloud.subset(pick)
    pos = np.asarray(scene.meta["scanner_positions"][0])
    colour, _ = panorama(cloud, pos, width)
    grey = (cloud.rgb @ np.array([0.3, 0.59, 0.11]) / 255.0)[:, None] * np.ones(3) * 0.8 + 0.15
    palette = np.array(
        [[0.9, 0.1, 0.1], [0.1, 0.4, 0.95], [0.95, 0.7, 0.0], [0.0, 0.75, 0.3], [0.8, 0.2, 0.9]]
    )
    crack = cloud.instance > 0
    grey[crack] = palette[(cloud.instance[crack] - 1) % len(palette)]
    truth, _ = panorama(cloud, pos, width, grey)
    h, w = colour.shape[:2]
    inches = 12.0
    fig, axes = plt.subplots(2, 1, figsize=(inches, 2 * inches * h / w + 0.8), dpi=width / inches)
    m = scene.meta
    axes[0].imshow(np.clip(colour, 0, 1), interpolation="bilinear")
    axes[0].set_title(
        f"synthetic {m['kind']} '{m['preset']}' seed {m['seed']}: {len(scene.cloud):,} points, "
        f"{len(scene.cracks)} cracks (colour, seen from scanner 1)",
        fontsize=10,
    )
    axes[1].imshow(np.clip(truth, 0, 1), interpolation="bilinear")
    axes[1].set_title("true crack instances", fontsize=10)
    for ax in axes:
        ax.set_axis_off()
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, overwrite=overwrite) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path

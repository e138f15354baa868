"""Large simulated scans written a panel at a time: no whole-scan array in memory.

A scene of ``n`` panels is ``n`` scenes of one preset (seeds ``seed .. seed + n - 1``) set side
by side along x, 0.5 m apart, with their crack ids numbered on. Each panel is simulated, kept
in a temporary file beside the output and then written on to it chunk by chunk
(:class:`~pointcrack3d.io.chunks.ChunkWriter`), so memory holds one panel.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.synth.scene import Scene, scene_from_config, write_truth_rows

#: Metres between neighbouring panels.
GAP = 0.5


def write_panels(
    config, n_panels: int, out: Path, tables: list[Path], *, overwrite: bool = False
) -> tuple[int, int, int]:
    """Simulate ``n_panels`` panels of ``config`` (a SynthConfig) into the cloud ``out`` and the
    crack tables ``tables`` (CSV, JSON). Returns (points, crack points, cracks)."""
    from pointcrack3d.io import read_cloud, write_cloud
    from pointcrack3d.io.chunks import ChunkWriter
    from pointcrack3d.io.las import LasSummary

    out.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=".pointcrack3d-synth-", dir=out.parent))
    try:
        summary, files, rows, cracks = LasSummary(), [], [], []
        next_x, id_offset, n_points, n_crack = None, 0, 0, 0
        meta: dict = {}
        for k in range(n_panels):
            scene = scene_from_config(replace(config, seed=config.seed + k))
            cloud = scene.cloud
            dx = 0.0 if next_x is None else next_x - float(cloud.xyz[:, 0].min())
            shift = np.array([dx, 0.0, 0.0])
            moved = [
                replace(c, trace=c.trace + shift, branches=[b + shift for b in c.branches])
                for c in scene.cracks
            ]
            placed = replace(cloud, xyz=cloud.xyz + shift)
            for row, c in zip(Scene(placed, moved).crack_table(), moved, strict=True):
                rows.append({**row, "id": row["id"] + id_offset})
                cracks.append(replace(c, id=c.id + id_offset))
            instance = np.where(cloud.instance > 0, cloud.instance + id_offset, 0)
            placed = replace(placed, instance=instance.astype(np.int32), meta={})
            summary.update(placed)
            files.append(write_cloud(placed, scratch / f"panel_{k}.npz"))
            meta = meta or {**scene.meta, "panels": n_panels, "panel_gap_m": GAP}
            next_x = float(placed.xyz[:, 0].max()) + GAP
            id_offset += len(scene.cracks)
            n_points += len(placed)
            n_crack += int((placed.labels > 0).sum())
            del scene, cloud, placed
        writer = ChunkWriter(out, n_points, summary, overwrite=overwrite)
        try:
            for path in files:
                writer.write(_plain(read_cloud(path)))
                path.unlink()
            writer.close()
        except BaseException:
            writer.abort()
            raise
        write_truth_rows(rows, cracks, meta, tables[0], tables[1], overwrite=overwrite)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return n_points, n_crack, len(cracks)


def _plain(cloud: PointCloud) -> PointCloud:
    """The cloud without what reading a temporary file added to its meta."""
    return replace(cloud, meta={})

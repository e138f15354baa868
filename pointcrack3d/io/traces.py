"""Crack traces for GIS and CAD: GeoJSON (one feature per crack) and DXF (3D polylines).

Coordinates are the scan's own, in full float64 precision, three per vertex. The GeoJSON
features hold the crack table's values as properties and the traces as a 3D ``LineString``
(no branch) or ``MultiLineString`` (the main trace first, then each branch); a crack whose
trace has fewer than two vertices has a null geometry. The file names no coordinate reference
system: it is the scan's, which QGIS asks for or takes from the project. The DXF drawing
(AutoCAD 2010, written with ezdxf) has one 3D polyline per trace, main traces on layer
``CRACKS`` and branches on ``CRACK_BRANCHES``, each tagged with its crack's id, length and
widths as extended data of the application ``POINTCRACK3D``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pointcrack3d.io.atomic import atomic_path

__all__ = ["read_geojson", "write_dxf", "write_geojson", "APPID", "MAIN_LAYER", "BRANCH_LAYER"]

#: DXF application id of the extended data on each polyline.
APPID = "POINTCRACK3D"
#: DXF layer of the main traces.
MAIN_LAYER = "CRACKS"
#: DXF layer of the branches.
BRANCH_LAYER = "CRACK_BRANCHES"


def _lines(row) -> list[list[list[float]]]:
    return [np.asarray(t, dtype=np.float64).tolist() for t in row.traces if len(t) >= 2]


def _geometry(row) -> dict | None:
    lines = _lines(row)
    if not lines:
        return None
    if len(lines) == 1:
        return {"type": "LineString", "coordinates": lines[0]}
    return {"type": "MultiLineString", "coordinates": lines}


def write_geojson(rows: Sequence, path: str | Path, *, overwrite: bool = False) -> None:
    """Write the cracks (:class:`~pointcrack3d.measure.CrackMeasure` rows) as a GeoJSON
    FeatureCollection, atomically (module docstring)."""
    from pointcrack3d.measure import table_record

    features = [
        {"type": "Feature", "id": int(row.id), "geometry": _geometry(row),
         "properties": table_record(row)}
        for row in rows
    ]  # fmt: skip
    text = json.dumps({"type": "FeatureCollection", "features": features}, allow_nan=False)
    with atomic_path(path, overwrite=overwrite) as tmp:
        Path(tmp).write_text(text + "\n")


def read_geojson(path: str | Path) -> list[tuple[dict, list[np.ndarray]]]:
    """The features of a file :func:`write_geojson` wrote: (properties, traces) per crack."""
    data = json.loads(Path(path).read_text())
    out = []
    for feature in data["features"]:
        geometry = feature["geometry"]
        if geometry is None:
            lines = []
        elif geometry["type"] == "LineString":
            lines = [np.array(geometry["coordinates"], dtype=np.float64)]
        else:
            lines = [np.array(c, dtype=np.float64) for c in geometry["coordinates"]]
        out.append((feature["properties"], lines))
    return out


def _xdata(row) -> list[tuple[int, object]]:
    values = [(1071, int(row.id))]
    for name in ("length_m", "total_length_m", "width_mean_m", "width_max_m"):
        value = float(getattr(row, name))
        values += [(1000, name), (1040, value if math.isfinite(value) else 0.0)]
    return values


def write_dxf(rows: Sequence, path: str | Path, *, overwrite: bool = False) -> None:
    """Write the crack traces as 3D polylines in a DXF drawing, atomically (module
    docstring)."""
    import ezdxf

    doc = ezdxf.new("R2010")
    doc.appids.add(APPID)
    doc.layers.add(MAIN_LAYER, color=1)
    doc.layers.add(BRANCH_LAYER, color=3)
    space = doc.modelspace()
    for row in rows:
        for k, trace in enumerate(row.traces):
            if len(trace) < 2:
                continue
            layer = MAIN_LAYER if k == 0 else BRANCH_LAYER
            line = space.add_polyline3d(
                [tuple(map(float, v)) for v in trace], dxfattribs={"layer": layer}
            )
            line.set_xdata(APPID, _xdata(row))
    with atomic_path(path, overwrite=overwrite) as tmp:
        doc.saveas(tmp)

"""The crack traces written as GeoJSON and DXF read back to the same vertices and values."""

from __future__ import annotations

import json

import ezdxf
import numpy as np
import pytest

from pointcrack3d.errors import OutputExistsError
from pointcrack3d.io.traces import (
    APPID,
    BRANCH_LAYER,
    MAIN_LAYER,
    read_geojson,
    write_dxf,
    write_geojson,
)
from pointcrack3d.measure import TABLE_COLUMNS, measure_cracks
from tests.test_instances import band

#: Survey coordinates: the vertices must keep their millimetres.
OFFSET = np.array([512_345.678, 7_012_345.432, 1_234.5])


@pytest.fixture(scope="module")
def rows():
    angle = np.radians(60)
    tip = (0.5 + 0.45 * np.cos(angle), 0.45 * np.sin(angle))
    y_crack = np.vstack([band((0, 0), (1, 0)), band((0.5, 0.006), tip)])
    straight = band((0, 1), (0.8, 1.3))
    xyz = np.vstack([y_crack, straight]) + OFFSET
    ids = np.repeat([1, 2], [len(y_crack), len(straight)])
    return measure_cracks(xyz, ids, probs=np.full(len(xyz), 0.75))


def test_rows_carry_3d_traces_in_the_scan_coordinates(rows):
    y_crack, straight = rows
    assert len(y_crack.traces) == 2 and len(straight.traces) == 1
    for trace in y_crack.traces + straight.traces:
        assert trace.shape[1] == 3 and trace.dtype == np.float64
        # On the crack, in the plane z = OFFSET z, within the crack's extent.
        assert np.abs(trace[:, 2] - OFFSET[2]).max() < 1e-6
        local = trace[:, :2] - OFFSET[:2]
        assert local.min() > -0.05 and local.max() < 1.35
    # The main trace runs tip to tip; its length is the polyline's, less δ.
    main = y_crack.traces[0]
    assert np.linalg.norm(np.diff(main, axis=0), axis=1).sum() == pytest.approx(
        y_crack.length_m, abs=0.01
    )


def test_geojson_reads_back_to_the_same_vertices_and_table(tmp_path, rows):
    path = tmp_path / "scan.cracks.geojson"
    write_geojson(rows, path)
    data = json.loads(path.read_text())
    assert data["type"] == "FeatureCollection"
    types = [f["geometry"]["type"] for f in data["features"]]
    assert types == ["MultiLineString", "LineString"]
    back = read_geojson(path)
    for (props, lines), row in zip(back, rows, strict=True):
        assert list(props) == list(TABLE_COLUMNS)
        assert props["id"] == row.id and props["n_branches"] == row.n_branches
        assert props["total_length_m"] == row.total_length_m
        assert len(lines) == len(row.traces)
        for got, want in zip(lines, row.traces, strict=True):
            np.testing.assert_array_equal(got, want)
    with pytest.raises(OutputExistsError):
        write_geojson(rows, path)


def test_dxf_reads_back_to_the_same_polylines(tmp_path, rows):
    path = tmp_path / "scan.cracks.dxf"
    write_dxf(rows, path)
    doc = ezdxf.readfile(path)
    lines = list(doc.modelspace().query("POLYLINE"))
    assert [p.dxf.layer for p in lines] == [MAIN_LAYER, BRANCH_LAYER, MAIN_LAYER]
    want = [rows[0].traces[0], rows[0].traces[1], rows[1].traces[0]]
    for line, trace in zip(lines, want, strict=True):
        assert line.is_3d_polyline
        vertices = np.array([tuple(v.dxf.location) for v in line.vertices])
        np.testing.assert_allclose(vertices, trace, rtol=0, atol=1e-9)
    ids = [dict(line.get_xdata(APPID))[1071] for line in lines]
    assert ids == [1, 1, 2]


def test_no_cracks_write_empty_files(tmp_path):
    write_geojson([], tmp_path / "none.geojson")
    assert read_geojson(tmp_path / "none.geojson") == []
    write_dxf([], tmp_path / "none.dxf")
    assert len(ezdxf.readfile(tmp_path / "none.dxf").modelspace().query("POLYLINE")) == 0

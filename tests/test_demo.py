"""``pointcrack3d demo``, the README's first command, end to end on its tiny scene."""

from __future__ import annotations

import csv
import json

import numpy as np

from pointcrack3d.cli import main
from pointcrack3d.io import read_cloud

OUTPUTS = (
    "scan.ply", "truth.cracks.csv", "truth.cracks.json", "scan.cracks.config.yaml",
    "scan.cracks.ply", "scan.cracks.csv", "scan.cracks.json", "scan.cracks.geojson",
    "scan.cracks.dxf", "metrics.md", "metrics.csv",
    "metrics.json", "demo.png",
)  # fmt: skip


def test_demo_writes_every_output_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "demo-out"
    assert main(["demo", str(out), "--no-progress", "--preset", "tiny"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    scan, labelled = read_cloud(out / "scan.ply"), read_cloud(out / "scan.cracks.ply")
    np.testing.assert_array_equal(labelled.xyz, scan.xyz)  # every point, in order
    ids = np.asarray(labelled.fields["crack_id"])
    with open(out / "scan.cracks.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [int(r["id"]) for r in table] == list(range(1, int(ids.max()) + 1))
    assert [int(r["n_points"]) for r in table] == np.bincount(ids)[1:].tolist()
    with open(out / "truth.cracks.csv", newline="") as fh:
        n_true = len(list(csv.DictReader(fh)))
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_true"] == n_true and metrics["n_pred"] == len(table)
    assert metrics["width_source"] == "measured"
    printed = capsys.readouterr().out
    assert f"found {len(table)} cracks" in printed and "| cr_det |" in printed
    # A second run without --overwrite stops before writing anything.
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main(["demo", str(out), "--no-progress", "--preset", "tiny"]) == 1
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert "exists" in capsys.readouterr().err

"""``pointcrack3d synth`` through ``main([...])`` and the files it writes."""

from __future__ import annotations

import csv
import json

import numpy as np
import yaml

from pointcrack3d.cli import main
from pointcrack3d.io import read_cloud
from pointcrack3d.synth import make_scene


def test_synth_writes_cloud_tables_and_config(tmp_path):
    out = tmp_path / "scan.npz"
    assert main(["synth", str(out), "--seed", "3"]) == 0
    scene = make_scene("tiny", 3)
    cloud = read_cloud(out)
    np.testing.assert_array_equal(cloud.xyz, scene.cloud.xyz)
    np.testing.assert_array_equal(cloud.labels, scene.cloud.labels)
    np.testing.assert_array_equal(cloud.instance, scene.cloud.instance)
    with open(tmp_path / "scan.truth.cracks.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["id"]) for r in rows] == [c.id for c in scene.cracks]
    assert [int(r["n_points"]) for r in rows] == [c.n_points for c in scene.cracks]
    doc = json.loads((tmp_path / "scan.truth.cracks.json").read_text())
    assert len(doc["cracks"]) == len(scene.cracks)
    np.testing.assert_allclose(doc["cracks"][0]["trace"], scene.cracks[0].trace)
    resolved = yaml.safe_load((tmp_path / "scan.synth.yaml").read_text())
    assert resolved["seed"] == 3 and resolved["preset"] == "tiny"


def test_synth_refuses_to_overwrite_then_overwrites(tmp_path, capsys):
    out = tmp_path / "scan.ply"
    assert main(["synth", str(out), "--cracks", "1"]) == 0
    assert main(["synth", str(out), "--cracks", "1"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main(["synth", str(out), "--cracks", "1", "--seed", "1", "--overwrite"]) == 0


def test_synth_survey_offset_and_bad_values(tmp_path):
    out = tmp_path / "a.npz"
    assert main(["synth", str(out), "--survey-offset", "--cracks", "0"]) == 0
    xyz = read_cloud(out).xyz
    assert xyz[:, 0].min() > 511_990 and xyz[:, 1].min() > 7_009_990
    assert main(["synth", str(tmp_path / "b.npz"), "--survey-offset", "1,2"]) == 2
    assert main(["synth", str(tmp_path / "c.npz"), "--kind", "cave"]) == 2
    assert main(["synth", str(tmp_path / "d.npz"), "--scans", "0"]) == 1


def test_synth_spacing_samples_more_sparsely_and_is_recorded(tmp_path, capsys):
    dense, sparse = tmp_path / "dense.npz", tmp_path / "sparse.npz"
    assert main(["synth", str(dense), "--seed", "2"]) == 0
    assert main(["synth", str(sparse), "--seed", "2", "--spacing", "0.012"]) == 0
    np.testing.assert_array_equal(
        read_cloud(sparse).xyz, make_scene("tiny", 2, spacing=0.012).cloud.xyz
    )
    n_dense, n_sparse = len(read_cloud(dense)), len(read_cloud(sparse))
    assert n_sparse < 0.5 * n_dense  # twice the tiny preset's 0.006 m: about a quarter as many
    assert yaml.safe_load((tmp_path / "sparse.synth.yaml").read_text())["spacing"] == 0.012
    assert main(["synth", str(tmp_path / "bad.npz"), "--spacing", "-1"]) == 1
    assert "0 < spacing <= 0.2 m" in capsys.readouterr().err
    assert not (tmp_path / "bad.npz").exists()


def test_synth_widths_bound_every_crack_and_are_recorded(tmp_path, capsys):
    out = tmp_path / "wide.npz"
    assert main(["synth", str(out), "--seed", "4", "--cracks", "6", "--widths", "0.04,0.08"]) == 0
    with open(tmp_path / "wide.truth.cracks.csv", newline="") as fh:
        widths = [float(r["width_max_m"]) for r in csv.DictReader(fh)]
    assert widths and all(0.04 - 1e-9 <= w <= 0.08 + 1e-9 for w in widths)
    np.testing.assert_array_equal(
        read_cloud(out).xyz, make_scene("tiny", 4, n_cracks=6, width_range=(0.04, 0.08)).cloud.xyz
    )
    assert yaml.safe_load((tmp_path / "wide.synth.yaml").read_text())["width_range"] == [0.04, 0.08]
    for bad in ("0.08,0.04", "0,0.1", "0.05", "a,b"):
        assert main(["synth", str(tmp_path / "bad.npz"), "--widths", bad]) in (1, 2)
        assert "width" in capsys.readouterr().err
    assert not (tmp_path / "bad.npz").exists()


def test_synth_panels_are_the_scenes_side_by_side(tmp_path):
    out = tmp_path / "big.laz"
    assert main(["synth", str(out), "--seed", "3", "--panels", "3"]) == 0
    scenes = [make_scene("tiny", s) for s in (3, 4, 5)]
    cloud = read_cloud(out)
    assert len(cloud) == sum(len(s.cloud) for s in scenes)
    lo = 0
    shifts = []
    for scene in scenes:
        part = slice(lo, lo + len(scene.cloud))
        delta = cloud.xyz[part] - scene.cloud.xyz
        # each panel is its own scene moved along x only (to LAS's millimetres)
        np.testing.assert_allclose(delta[:, 1:], 0, atol=1e-3)
        assert np.ptp(delta[:, 0]) < 2e-3
        shifts.append(float(delta[:, 0].mean()))
        np.testing.assert_array_equal(cloud.labels[part], scene.cloud.labels)
        lo += len(scene.cloud)
    assert abs(shifts[0]) < 1e-3 and shifts[0] < shifts[1] < shifts[2]
    # the panels do not overlap, and crack ids run on from panel to panel
    n_cracks = [len(s.cracks) for s in scenes]
    assert set(np.unique(cloud.instance)) == set(range(sum(n_cracks) + 1))
    rows = list(csv.DictReader(open(tmp_path / "big.truth.cracks.csv", newline="")))
    assert [int(r["id"]) for r in rows] == list(range(1, sum(n_cracks) + 1))
    second = [c.n_points for c in scenes[1].cracks]
    assert [int(r["n_points"]) for r in rows[n_cracks[0] : n_cracks[0] + n_cracks[1]]] == second
    config = yaml.safe_load((tmp_path / "big.synth.yaml").read_text())
    assert config["panels"] == 3


def test_synth_material_units_veins_and_noise_options(tmp_path, capsys):
    out = tmp_path / "wall.ply"
    args = ["--seed", "4", "--material", "masonry", "--intensity-units", "counts"]
    assert main(["synth", str(out), *args, "--veins", "3", "--range-noise", "0.001"]) == 0
    scene = make_scene("tiny", 4, material="masonry", intensity_units="counts", n_veins=3,
                       range_noise=0.001)  # fmt: skip
    cloud = read_cloud(out)
    np.testing.assert_allclose(cloud.xyz, scene.cloud.xyz)
    np.testing.assert_array_equal(cloud.intensity, scene.cloud.intensity)
    assert cloud.intensity.max() > 1000
    resolved = yaml.safe_load((tmp_path / "wall.synth.yaml").read_text())
    assert resolved["material"] == "masonry" and resolved["n_veins"] == 3
    capsys.readouterr()
    assert main(["synth", str(tmp_path / "x.ply"), "--material", "wood"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "wood" in err[-1] and "Traceback" not in "".join(err)
    assert main(["synth", str(tmp_path / "y.ply"), "--range-noise", "1"]) == 1
    assert "range_noise" in capsys.readouterr().err

"""evaluate on labelled clouds: truth + detect's fields -> point and crack scores."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError, OutputExistsError
from pointcrack3d.evaluate import (
    REAL_CRACK_COLUMNS,
    evaluate_clouds,
    evaluate_detection,
    evaluate_many,
    metrics_markdown,
    write_real_cracks,
)


def _labelled(shift: float = 0.0) -> PointCloud:
    """Two 4 cm-wide true cracks on a 1 cm grid; crack 1 found whole, crack 2 missed,
    one false cluster."""
    i, j = (a.ravel() for a in np.meshgrid(np.arange(100), np.arange(100), indexing="ij"))
    xyz = np.c_[i * 0.01 + shift, j * 0.01, np.zeros(i.size)]
    inst = np.zeros(i.size, np.int32)
    inst[(i >= 18) & (i < 22)] = 1
    inst[(i >= 58) & (i < 62)] = 2
    pred = np.where(inst == 1, 1, 0).astype(np.int32)
    pred[(i >= 89) & (i < 92) & (j < 30)] = 2
    prob = np.where(pred > 0, 0.9, 0.1).astype(np.float32)
    return PointCloud(xyz=xyz, labels=(inst > 0).astype(np.int32), instance=inst,
                      fields={"crack_id": pred, "crack_prob": prob})  # fmt: skip


def test_scores_of_a_hand_made_detection():
    m = evaluate_detection(_labelled())
    assert m["n_true"] == 2 and m["n_pred"] == 2
    assert m["cr_det"] == 0.5 and m["cr_pre"] == 0.5 and m["cr_con"] == 1.0
    assert m["alpha"] == 0.5
    n1 = int((_labelled().instance == 1).sum())
    assert m["tp"] == n1 and m["fn"] == n1  # the two cracks have the same size
    assert m["recall"] == 0.5
    assert m["cr_det_wide"] == 0.5  # both cracks are 4 cm wide, measured on the points
    assert m["width_source"] == "measured"
    assert m["count_ratio"] == 1.0 and m["n_pairs"] == 1
    assert m["median_length_ratio"] == pytest.approx(1.0) and m["width_ok_share"] == 1.0


def test_pooled_row_counts_every_crack_once():
    rows = evaluate_many([_labelled(), _labelled(shift=5.0)])
    assert [r["cloud"] for r in rows][-1] == "all"
    assert rows[-1]["n_true"] == 4 and rows[-1]["n_pred"] == 4
    assert rows[-1]["cr_det"] == 0.5 and rows[-1]["tp"] == 2 * rows[0]["tp"]
    table = metrics_markdown(rows)
    assert table.count("\n") >= 10 and "| cr_det |" in table


def test_needs_detect_fields_and_truth():
    cloud = _labelled()
    with pytest.raises(BadInputError, match="crack_id"):
        evaluate_detection(PointCloud(xyz=cloud.xyz, labels=cloud.labels))
    bare = PointCloud(xyz=cloud.xyz, fields=dict(cloud.fields))
    with pytest.raises(BadInputError, match="truth labels"):
        evaluate_detection(bare)


def test_real_crack_table_names_the_missed_crack(tmp_path):
    rows, tables = evaluate_clouds([_labelled(), _labelled(shift=5.0)])
    assert rows == evaluate_many([_labelled(), _labelled(shift=5.0)])
    assert len(tables) == 2  # none for the pooled row
    first = tables[0]
    assert [r["id"] for r in first] == [1, 2]
    assert [r["detected"] for r in first] == [1, 0] and [r["n_hits"] for r in first] == [1, 0]
    n1 = int((_labelled().instance == 1).sum())
    assert [r["n_points"] for r in first] == [n1, n1]
    assert [r["found_points"] for r in first] == [n1, 0]
    assert [r["mean_prob"] for r in first] == pytest.approx([0.9, 0.1])
    for r in first:  # 100 points along, 1 m of trace: about 4 points per cm across 4 columns
        assert r["length_m"] == pytest.approx(0.99, abs=0.02)
        assert r["points_per_m"] == pytest.approx(r["n_points"] / r["length_m"])
    path = write_real_cracks(first, tmp_path / "t.real-cracks.csv")
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(REAL_CRACK_COLUMNS) and len(lines) == 3
    assert lines[2].startswith("2,") and lines[2].endswith(",0,0,0,nan,nan,nan,0")
    # The found crack is matched to predicted crack 1, which is the same points: same length
    # and width.
    found = first[0]
    assert found["pred_id"] == 1 and found["length_ratio"] == pytest.approx(1.0)
    assert found["pred_width_max_m"] == pytest.approx(found["width_max_m"])
    assert found["width_ok"] == 1
    with pytest.raises(OutputExistsError):
        write_real_cracks(first, path)


def _table(path, rows, kind="csv"):
    import json

    if kind == "json":
        path.write_text(json.dumps([{"id": i, "width_max_m": w, "n_points": 1} for i, w in rows]))
    else:
        path.write_text("id,n_points,width_max_m\n" + "".join(f"{i},1,{w}\n" for i, w in rows))
    return path


def test_true_widths_decide_which_cracks_are_wide(tmp_path):
    from pointcrack3d.evaluate import read_true_widths

    # Measured, both cracks are 4 cm wide; by the table only the missed crack 2 is wide.
    csv_table = _table(tmp_path / "t.csv", [(1, 0.01), (2, 0.05), (7, 0.3)])
    json_table = _table(tmp_path / "t.json", [(1, 0.01), (2, 0.05)], kind="json")
    assert read_true_widths(csv_table) == {1: 0.01, 2: 0.05, 7: 0.3}  # 7: no points, ignored
    assert read_true_widths(json_table) == {1: 0.01, 2: 0.05}
    widths = [read_true_widths(csv_table), read_true_widths(json_table)]
    rows, tables = evaluate_clouds([_labelled(), _labelled(shift=5.0)], true_widths=widths)
    assert [r["n_wide"] for r in rows] == [1, 1, 2]
    assert [r["cr_det_wide"] for r in rows] == [0.0, 0.0, 0.0]
    assert {r["width_source"] for r in rows} == {"table"}
    assert [r["true_width_max_m"] for r in tables[0]] == [0.01, 0.05]
    assert [r["cr_det"] for r in rows] == [0.5, 0.5, 0.5]  # the rest is unchanged
    # Crack 1 wide by the table: the pooled rate is 1 of 2.
    widths[1] = {1: 0.04, 2: 0.0}
    rows, _ = evaluate_clouds([_labelled(), _labelled(shift=5.0)], true_widths=widths)
    assert [r["n_wide"] for r in rows] == [1, 1, 2] and rows[-1]["cr_det_wide"] == 0.5
    measured, tables = evaluate_clouds([_labelled()])
    assert measured[0]["width_source"] == "measured" and measured[0]["n_wide"] == 2
    assert np.isnan(tables[0][0]["true_width_max_m"])


@pytest.mark.parametrize(
    "text, problem",
    [
        ("id,width\n1,0.1\n", "no width_max_m"),
        ("id,width_max_m\n1,wide\n", "must be numbers"),
        ("id,width_max_m\n1.5,0.1\n", "bad id"),
        ("id,width_max_m\n1,-0.1\n", "bad id"),
        ("id,width_max_m\n1,0.1\n1,0.2\n", "appears twice"),
    ],
)
def test_bad_width_tables_name_the_file_and_the_problem(tmp_path, text, problem):
    from pointcrack3d.evaluate import read_true_widths

    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(BadInputError, match=problem) as err:
        read_true_widths(path)
    assert "bad.csv" in str(err.value)


def test_width_tables_must_cover_every_cloud_and_crack(tmp_path):
    from pointcrack3d.evaluate import read_true_widths

    with pytest.raises(BadInputError, match="cannot read"):
        read_true_widths(tmp_path / "none.csv")
    (tmp_path / "list.json").write_text('{"id": 1}')
    with pytest.raises(BadInputError, match="list of objects"):
        read_true_widths(tmp_path / "list.json")
    with pytest.raises(BadInputError, match=r"no row for real crack\(s\) \[2\]"):
        evaluate_clouds([_labelled()], true_widths=[{1: 0.1}])
    with pytest.raises(BadInputError, match="give one each"):
        evaluate_clouds([_labelled(), _labelled()], true_widths=[{1: 0.1, 2: 0.1}])


def test_cli_true_widths(tmp_path, capsys):
    import json

    from pointcrack3d.cli import main
    from pointcrack3d.io import write_cloud

    cloud = tmp_path / "scan.cracks.ply"
    write_cloud(_labelled(), cloud)
    table = _table(tmp_path / "scan.truth.cracks.csv", [(1, 0.01), (2, 0.05)])
    out = tmp_path / "m"
    assert main(["evaluate", str(cloud), "--true-widths", str(table), "-o", str(out)]) == 0
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert metrics["n_wide"] == 1 and metrics["width_source"] == "table"
    assert "true_width_max_m" in (tmp_path / "m.real-cracks.csv").read_text().splitlines()[0]
    args = ["evaluate", str(cloud), "--true-widths", str(table), str(table)]
    assert main(args) == 1
    assert "2 table(s) for 1 cloud(s)" in capsys.readouterr().err


def test_true_lengths_and_widths_from_a_table_are_compared_with_the_matched_crack(tmp_path):
    from pointcrack3d.evaluate import read_true_lengths, read_true_widths

    table = tmp_path / "truth.csv"
    table.write_text("id,width_max_m,length_m\n1,0.04,2.0\n2,0.2,1.0\n")
    assert read_true_lengths(table) == {1: 2.0, 2: 1.0}
    assert read_true_lengths(_table(tmp_path / "w.csv", [(1, 0.1)])) == {}  # no length_m column
    rows, tables = evaluate_clouds(
        [_labelled()],
        true_widths=[read_true_widths(table)],
        true_lengths=[read_true_lengths(table)],
    )
    found = tables[0][0]
    assert found["length_m"] == 2.0 and found["length_ratio"] == pytest.approx(0.5, abs=0.01)
    assert found["width_ok"] == 1  # 4 cm measured, 4 cm real
    assert rows[0]["median_length_ratio"] == pytest.approx(0.5, abs=0.01)
    with pytest.raises(BadInputError, match="length table"):
        evaluate_clouds([_labelled()], true_lengths=[{}, {}])


def test_evaluate_reads_detects_crack_table_and_measures_again_without_it(tmp_path):
    import json as _json

    from pointcrack3d.cli import main
    from pointcrack3d.evaluate import evaluate_clouds
    from pointcrack3d.io import read_cloud, write_cloud
    from pointcrack3d.synth import make_scene

    scan = write_cloud(make_scene("tiny", seed=3).cloud, tmp_path / "t.ply")
    assert main(["detect", str(scan), "-o", str(tmp_path / "out"), "--no-progress"]) == 0
    labelled = tmp_path / "out" / "t.cracks.ply"
    table = tmp_path / "out" / "t.cracks.json"
    written = {r["id"]: r["total_length_m"] for r in _json.loads(table.read_text())}

    def lengths():
        _, (real,) = evaluate_clouds([read_cloud(labelled)])
        return {r["pred_id"]: r["pred_length_m"] for r in real if r["pred_id"]}

    from_table = lengths()
    assert from_table and all(from_table[k] == written[k] for k in from_table)
    table.write_text("[]")  # a table that does not match the cloud's ids: measured again
    again = lengths()
    assert again.keys() == from_table.keys()
    np.testing.assert_allclose(list(again.values()), list(from_table.values()), rtol=1e-5)

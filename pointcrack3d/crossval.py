"""Leave-one-scan-out cross-validation: train on all scans but one, detect and score that one.

Each fold trains a model of the chosen kind (the network, or a baseline of
:mod:`pointcrack3d.baselines`) with the same configuration on every other scan, runs ``detect``
on the held-out scan with the detection values that training chose, and scores it as
``evaluate`` does. A fold's folder keeps its model and its scores, so a stopped run goes on
from the first unfinished fold.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config
from pointcrack3d.errors import BadInputError

#: Model kinds a fold can train.
KINDS = ("network", "gbm", "mpfh")
#: Columns of the cross-validation table, in order.
COLUMNS = (
    "fold", "scan", "kind", "points", "precision", "recall", "f1", "best_threshold_f1",
    "best_threshold", "threshold", "n_true", "n_pred", "count_ratio", "cr_det", "cr_con",
    "cr_pre", "train_s", "detect_s",
)  # fmt: skip


def _fold_names(clouds: Sequence[PointCloud]) -> list[str]:
    names = [Path(str(c.meta.get("path", f"scan{i + 1}"))).stem for i, c in enumerate(clouds)]
    return [f"fold-{i + 1}-{name}" for i, name in enumerate(names)]


def _train(kind: str, clouds, config: Config, folder: Path, init, progress: bool) -> Path:
    if kind != "network":
        from pointcrack3d.baselines import train_baseline

        return train_baseline(clouds, config, folder, kind)
    from pointcrack3d.train import train_model

    resume = (folder / "last.ckpt").is_file()
    return train_model(clouds, config, folder, resume=resume, init=None if resume else init,
                       progress=progress)  # fmt: skip


def _score(test: PointCloud, bundle, config: Config) -> dict[str, Any]:
    from pointcrack3d.dataset import with_instances
    from pointcrack3d.detect import detect_cloud
    from pointcrack3d.evaluate import evaluate_clouds

    t0 = time.perf_counter()
    found = detect_cloud(test, bundle, config.detect)
    seconds = time.perf_counter() - t0
    labelled = with_instances(test).with_fields(crack_prob=found.probs, crack_id=found.crack_ids)
    (row,), _ = evaluate_clouds([labelled], threshold=found.params.threshold)
    return {**row, "detect_s": seconds}


def crossval(
    clouds: Sequence[PointCloud],
    config: Config,
    out_dir: str | Path,
    *,
    kind: str = "network",
    init: str | Path | None = None,
    progress: bool = False,
    on_fold: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """One row of :data:`COLUMNS` per held-out scan, written to ``out_dir/crossval.csv``.

    Args:
        clouds: Labelled scans, at least two.
        kind: "network" (:func:`~pointcrack3d.train.train_model`, from ``init`` when given)
            or a baseline, "gbm" or "mpfh" (:func:`~pointcrack3d.baselines.train_baseline`).
        on_fold: Called with each fold's row as it is done.
    """
    if kind not in KINDS:
        raise BadInputError(None, f"--kind must be one of {list(KINDS)}, got {kind!r}")
    if len(clouds) < 2:
        raise BadInputError(None, "cross-validation needs at least two labelled scans")
    for cloud in clouds:
        if cloud.labels is None:
            raise BadInputError(cloud.meta.get("path"), "cross-validation needs crack labels")
    if init is not None and kind != "network":
        raise BadInputError(None, f"--init applies to --kind network only, not {kind}")
    from pointcrack3d.model.file import load_model

    out = Path(out_dir)
    _claim(out, clouds, config, kind, init)
    rows = []
    for i, (test, name) in enumerate(zip(clouds, _fold_names(clouds), strict=True)):
        folder = out / name
        done = folder / "fold.json"
        if done.is_file():
            row = json.loads(done.read_text())
        else:
            t0 = time.perf_counter()
            train = [c for j, c in enumerate(clouds) if j != i]
            model = _train(kind, train, config, folder, init, progress)
            seconds = time.perf_counter() - t0
            scores = _score(test, load_model(model), config)
            row = {"fold": i + 1, "scan": str(test.meta.get("path", name)), "kind": kind,
                   "points": len(test), "train_s": seconds, **scores}  # fmt: skip
            row = {k: row[k] for k in COLUMNS}
            from pointcrack3d.io.atomic import atomic_path

            with atomic_path(done, overwrite=True) as tmp:
                tmp.write_text(json.dumps(row, indent=1))
        rows.append(row)
        if on_fold is not None:
            on_fold(row)
    write_table(rows, out / "crossval.csv")
    return rows


def _claim(out: Path, clouds, config: Config, kind: str, init) -> None:
    """Record what this run is (``out/crossval.json``: kind, scans, init, configuration), or
    refuse a folder that holds the folds of another run, before any work."""
    from pointcrack3d.config import config_to_dict
    from pointcrack3d.io.atomic import atomic_path

    run = {
        "kind": kind,
        "scans": [str(c.meta.get("path", "")) for c in clouds],
        "init": None if init is None else str(init),
        "config": config_to_dict(config),
    }
    record = out / "crossval.json"
    if record.is_file():
        try:
            before = json.loads(record.read_text())
        except (OSError, json.JSONDecodeError):
            before = None
        if before != json.loads(json.dumps(run)):
            raise BadInputError(
                out,
                "holds the folds of another cross-validation (other scans, kind, --init "
                "or configuration); choose another folder or remove it",
            )
        return
    if out.exists() and any(out.glob("fold-*")):
        raise BadInputError(out, "holds fold folders but no crossval.json; choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(record, overwrite=True) as tmp:
        tmp.write_text(json.dumps(run, indent=1))


def write_table(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """The rows as CSV (:data:`COLUMNS`), written atomically."""
    from pointcrack3d.io.atomic import write_csv

    cells = ([_cell(row[c]) for c in COLUMNS] for row in rows)
    return write_csv(path, COLUMNS, cells, overwrite=True)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4f}" if math.isfinite(value) else "nan"
    return str(value)


def table_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The scores of every fold as a Markdown table."""
    shown = ("scan", "kind", "precision", "recall", "f1", "best_threshold_f1", "n_true",
             "n_pred", "cr_det", "cr_con", "cr_pre", "train_s")  # fmt: skip
    lines = ["| " + " | ".join(shown) + " |", "|" + " --- |" * len(shown)]
    for row in rows:
        cells = [Path(row["scan"]).name if c == "scan" else _cell(row[c]) for c in shown]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)

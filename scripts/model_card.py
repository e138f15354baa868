"""Write docs/model-card.md from docs/model-card.template.md and evaluate's pooled scores.

    python scripts/model_card.py WORKDIR_201 [WORKDIR_301 [WORKDIR_401]]

Each WORKDIR is one run of scripts/evaluate_default_model.sh (its metrics-all.json and
true-widths-all.json); a test set not given keeps a line saying it was not scored in this run.
"""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parent.parent
#: (label, key in evaluate's JSON, digits) of the rows of each table.
ROWS = (
    ("real cracks", "n_true", 0),
    ("predicted cracks (rows of the crack table)", "n_pred", 0),
    ("crack detection rate cr_det (α = 0.5)", "cr_det", 3),
    ("cr_det of cracks ≥ 3 cm wide", "cr_det_wide", 3),
    ("crack continuity cr_con", "cr_con", 3),
    ("crack precision cr_pre", "cr_pre", 3),
    ("point precision", "precision", 3),
    ("point recall", "recall", 3),
    ("point F1", "f1", 3),
)


def _cell(value, digits: int) -> str:
    if value is None:
        return "nan"
    return f"{value:.{digits}f}" if digits else str(int(value))


def table(work: Path) -> str:
    """The pooled scores of one test set: by measured widths and by the simulator's."""
    measured = json.loads((work / "metrics-all.json").read_text())
    true = json.loads((work / "true-widths-all.json").read_text())
    lines = ["| score | value |", "| --- | --: |"]
    for label, key, digits in ROWS:
        lines.append(f"| {label} | {_cell(measured.get(key), digits)} |")
    wide = _cell(true.get("cr_det_wide"), 3)
    lines.append(f"| cr_det of cracks ≥ 3 cm wide by the simulator's widths | {wide} |")
    return "\n".join(lines)


def main(works: list[str]) -> None:
    text = (ROOT / "docs" / "model-card.template.md").read_text()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    text = text.replace("{{DATE}}", datetime.date.today().isoformat())
    text = text.replace("{{COMMIT}}", commit or "unknown")
    for first in ("201", "301", "401"):
        given = [Path(w) for w in works if (Path(w) / f"test_{first}.ply").exists()]
        body = table(given[0]) if given else "Not scored in this run of `scripts/model_card.py`."
        text = text.replace("{{TABLE_" + first + "}}", body)
    out = ROOT / "docs" / "model-card.md"
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])

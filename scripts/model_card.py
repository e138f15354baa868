"""Write docs/model-card.md from docs/model-card.template.md and evaluate's pooled scores.

    python scripts/model_card.py WORKDIR [WORKDIR ...]

Each WORKDIR is one run of scripts/evaluate_default_model.sh (its metrics-all.json,
true-widths-all.json and per-scan true-widths-test_*.json); each gives a section of the card,
named by its seeds.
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
    ("predicted / real cracks", "count_ratio", 2),
    ("crack detection rate cr_det (α = 0.5)", "cr_det", 3),
    ("cr_det of cracks ≥ 3 cm wide", "cr_det_wide", 3),
    ("crack continuity cr_con", "cr_con", 3),
    ("crack precision cr_pre", "cr_pre", 3),
    ("point precision", "precision", 3),
    ("point recall", "recall", 3),
    ("point F1", "f1", 3),
)
#: Rows from the run with the simulator's widths and lengths.
TRUE_ROWS = (
    ("cr_det of cracks ≥ 3 cm wide by the simulator's widths", "cr_det_wide", 3),
    (
        "median length ratio, matched crack / simulated",
        "median_length_ratio",
        2,
    ),
    ("share of matched widths within 25 % or 5 mm of the simulator's", "width_ok_share", 2),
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
    for label, key, digits in TRUE_ROWS:
        lines.append(f"| {label} | {_cell(true.get(key), digits)} |")
    ratios = [json.loads(p.read_text()).get("count_ratio") for p in
              sorted(work.glob("true-widths-test_*.json"))]  # fmt: skip
    ratios = [r for r in ratios if r is not None]
    if ratios:
        span = f"{min(ratios):.2f} – {max(ratios):.2f}"
        lines.append(f"| predicted / real cracks, lowest and highest scan | {span} |")
    return "\n".join(lines)


def seeds(work: Path) -> str:
    numbers = sorted(int(p.stem.split("_")[1]) for p in work.glob("test_*.ply"))
    return f"{numbers[0]}–{numbers[-1]}" if numbers else work.name


def main(works: list[str]) -> None:
    text = (ROOT / "docs" / "model-card.template.md").read_text()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    text = text.replace("{{DATE}}", datetime.date.today().isoformat())
    text = text.replace("{{COMMIT}}", commit or "unknown")
    sections = [f"### Seeds {seeds(Path(w))}\n\n{table(Path(w))}" for w in works]
    text = text.replace("{{TABLES}}", "\n\n".join(sections) or "Not scored.")
    out = ROOT / "docs" / "model-card.md"
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])

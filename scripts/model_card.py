"""Write docs/model-card.md from docs/model-card.template.md and evaluate's pooled scores.

    python scripts/model_card.py WORKDIR[,ROCKWORK] ... [--real REALWORK[,ROCKREAL]]
        [--crossval CVDIR ...]
    python scripts/model_card.py --crossval CVDIR ... --keep


Each WORKDIR is one run of scripts/evaluate_default_model.sh (its metrics-all.json,
true-widths-all.json and per-scan true-widths-test_*.json) with the default model, and
ROCKWORK the same test set's run with the rock model (``--model rock``); each gives a section
of the card, named by its seeds, with a column per model. REALWORK (and ROCKREAL) is a run of
scripts/evaluate_real.sh (a shipped model on real labelled scans, out of the box); each CVDIR
a run of ``pointcrack3d crossval`` (its crossval.csv), for the section on training with a
user's own scans. With ``--keep`` only the cross-validation tables of the card as it stands are
written anew (between its ``<!-- crossval -->`` marks), the rest kept.
"""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parent.parent
#: The marks around the cross-validation tables in the card (``--keep`` rewrites between them).
CV_OPEN, CV_CLOSE = "<!-- crossval -->\n", "<!-- /crossval -->"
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


#: Column names of the models a comma-separated WORKDIR list scores, in order.
MODELS = ("default", "rock")


def table(works: list[Path]) -> str:
    """The pooled scores of one test set, a column per model: by measured widths and by the
    simulator's."""
    measured = [json.loads((w / "metrics-all.json").read_text()) for w in works]
    true = [json.loads((w / "true-widths-all.json").read_text()) for w in works]
    names = " | ".join(MODELS[: len(works)])
    lines = [f"| score | {names} |", "| --- |" + " --: |" * len(works)]
    for label, key, digits in ROWS:
        cells = " | ".join(_cell(m.get(key), digits) for m in measured)
        lines.append(f"| {label} | {cells} |")
    for label, key, digits in TRUE_ROWS:
        cells = " | ".join(_cell(m.get(key), digits) for m in true)
        lines.append(f"| {label} | {cells} |")
    spans = []
    for work in works:
        ratios = [json.loads(p.read_text()).get("count_ratio") for p in
                  sorted(work.glob("true-widths-test_*.json"))]  # fmt: skip
        ratios = [r for r in ratios if r is not None]
        spans.append(f"{min(ratios):.2f} – {max(ratios):.2f}" if ratios else "nan")
    lines.append(f"| predicted / real cracks, lowest and highest scan | {' | '.join(spans)} |")
    return "\n".join(lines)


def seeds(work: Path) -> str:
    numbers = sorted(int(p.stem.split("_")[1]) for p in work.glob("test_*.ply"))
    return f"{numbers[0]}–{numbers[-1]}" if numbers else work.name


def real_table(works: list[Path]) -> str:
    """Per real scan and model: the point scores at the model's operating point, and the best
    single threshold's F1 on its probabilities."""
    head = "| scan | model | points | crack points | P | R | F1 | best threshold F1 | cracks |"
    lines = [head, "| --- | --- | --: | --: | --: | --: | --: | --: | --: |"]
    rows = []
    for name, work in zip(MODELS, works, strict=False):
        for path in sorted(work.glob("metrics-*.json")):
            if path.stem == "metrics-all":
                continue
            m = json.loads(path.read_text())
            best = m.get("best_threshold_f1")
            points, crack = m["tp"] + m["fp"] + m["fn"] + m["tn"], m["tp"] + m["fn"]
            rows.append((Path(m["cloud"]).name, MODELS.index(name), (
                f"| {Path(m['cloud']).name} | {name} | {points} | {crack} | "
                f"{_cell(m.get('precision'), 3)} | {_cell(m.get('recall'), 3)} | "
                f"{_cell(m.get('f1'), 3)} | {_cell(best, 3)} | {m['n_pred']} for {m['n_true']} |"
            )))  # fmt: skip
    lines += [row for _, _, row in sorted(rows)]
    return "\n".join(lines)


def crossval_table(folder: Path) -> str:
    """A crossval run's per-scan table (its crossval.csv) in Markdown, as crossval prints it."""
    import csv

    from pointcrack3d.crossval import table_markdown

    with open(folder / "crossval.csv", newline="") as fh:
        return table_markdown(list(csv.DictReader(fh)))


def main(args: list[str]) -> None:
    if not args or {"-h", "--help"} & set(args):
        print(__doc__)
        return
    missing = [a for a in args if not a.startswith("--") and not all(
        Path(p).is_dir() for p in a.split(","))]  # fmt: skip
    if missing:
        raise SystemExit(f"model_card: {missing[0]}: not a folder of a run")
    works, real, cv = [], None, []
    target = works
    keep = "--keep" in args
    args = [a for a in args if a != "--keep"]
    for arg in args:
        if arg == "--real":
            target = "real"
        elif arg == "--crossval":
            target = cv
        elif target == "real":
            real, target = [Path(w) for w in arg.split(",")], works
        else:
            target.append(arg)
    out = ROOT / "docs" / "model-card.md"
    cv_sections = [f"#### {Path(d).name}\n\n{crossval_table(Path(d))}" for d in cv]
    if keep:
        head, rest = out.read_text().split(CV_OPEN, 1)
        tail = rest.split(CV_CLOSE, 1)[1]
        out.write_text(head + CV_OPEN + "\n\n".join(cv_sections) + "\n" + CV_CLOSE + tail)
        print(f"wrote {out} (cross-validation tables only)")
        return
    text = (ROOT / "docs" / "model-card.template.md").read_text()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    text = text.replace("{{DATE}}", datetime.date.today().isoformat())
    text = text.replace("{{COMMIT}}", commit or "unknown")
    sections = []
    for arg in works:
        dirs = [Path(w) for w in arg.split(",")]
        sections.append(f"### Seeds {seeds(dirs[0])}\n\n{table(dirs)}")
    text = text.replace("{{TABLES}}", "\n\n".join(sections) or "Not scored.")
    text = text.replace("{{REAL}}", real_table(real) if real else "Not scored.")
    text = text.replace("{{CROSSVAL}}", "\n\n".join(cv_sections) or "Not scored.")
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])

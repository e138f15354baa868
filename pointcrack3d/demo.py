"""``pointcrack3d demo``: simulate a scan, detect, score and draw — the whole pipeline at once."""

from __future__ import annotations

from pathlib import Path

from pointcrack3d.config import DetectConfig, save_config


def run_demo(
    out_dir: str | Path,
    *,
    preset: str = "train",
    seed: int = 2026,
    model: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> str:
    """Make a synthetic scan, detect its cracks with ``model`` and write everything to ``out_dir``.

    Writes ``scan.ply`` (the simulated scan with its true labels), ``scan.cracks.ply`` /
    ``.csv`` / ``.json`` / ``.geojson`` / ``.dxf`` (detect's outputs), ``metrics.md`` /
    ``.csv`` / ``.json``, ``truth.cracks.csv`` (the simulated cracks) and ``demo.png`` (the
    points, and each crack's traces and id).

    Returns:
        A printable summary: the crack table and the scores.
    """
    from pointcrack3d.detect import (
        detect_cloud,
        detection_outputs,
        resolved_config,
        write_detection,
    )
    from pointcrack3d.evaluate import evaluate_detection, metrics_markdown
    from pointcrack3d.io import write_cloud
    from pointcrack3d.metrics import write_metrics
    from pointcrack3d.model.file import load_model
    from pointcrack3d.report import render_cloud
    from pointcrack3d.synth import make_scene, write_crack_truth

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = make_scene(preset, seed=seed)
    scan_path = write_cloud(scene.cloud, out / "scan.ply", overwrite=overwrite)
    write_crack_truth(
        scene, out / "truth.cracks.csv", out / "truth.cracks.json", overwrite=overwrite
    )
    bundle = load_model(model)
    config = resolved_config(DetectConfig(), bundle)
    detection = detect_cloud(scene.cloud, bundle, config, progress=progress)
    outputs = detection_outputs(out, "scan", ".ply")
    labelled = write_detection(scene.cloud, detection, outputs, overwrite=overwrite)
    save_config(config, outputs["config"])
    metrics = evaluate_detection(labelled, threshold=config.threshold)
    rows = [{"cloud": str(outputs["cloud"]), **metrics}]
    write_metrics(rows[0], out / "metrics", overwrite=overwrite)
    truth = scene.cloud.labels > 0
    pred = detection.crack_ids > 0
    picture = render_cloud(
        out / "demo.png",
        scene.cloud.xyz,
        scene.cloud.rgb,
        truth=truth,
        pred=pred,
        title=f"{len(detection.cracks)} cracks found ({len(scene.cracks)} simulated): "
        "TP blue, FN red, FP cyan; traces and ids yellow",
        traces=[(c.id, c.traces) for c in detection.cracks],
    )
    lines = [
        f"scan: {scan_path} ({len(scene.cloud)} points, {len(scene.cracks)} simulated cracks, "
        f"{int(truth.sum())} crack points)",
        f"found {len(detection.cracks)} cracks ({int(pred.sum())} points) -> {outputs['cloud']}",
        "",
        "| id | points | length m | with branches m | branches | width mean cm | width max cm "
        "| trend° | plunge° | prob |",
        "| --: | --: | --: | --: | --: | --: | --: | --: | --: | --: |",
    ]
    for c in detection.cracks:
        lines.append(
            f"| {c.id} | {c.n_points} | {c.length_m:.2f} | {c.total_length_m:.2f} | "
            f"{c.n_branches} | {c.width_mean_m * 100:.1f} | "
            f"{c.width_max_m * 100:.1f} | {c.trend_deg:.0f} | {c.plunge_deg:.0f} | "
            f"{c.mean_prob:.2f} |"
        )
    lines += ["", metrics_markdown(rows), "", f"picture: {picture}"]
    return "\n".join(lines)

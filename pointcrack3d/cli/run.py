"""Commands that run a model and score it: ``detect``, ``evaluate`` and ``demo``."""

from __future__ import annotations

import argparse
import glob
import time
from dataclasses import replace
from pathlib import Path

from pointcrack3d.cli.options import (
    MODEL_HELP,
    add_config_arguments,
    add_config_option,
    add_input_arguments,
    check_outputs,
    input_mapping,
    read_input,
    resolve_config,
)


def _plan(args: argparse.Namespace) -> list:
    """(scan, its outputs) for every scan, each checked before any work starts; two scans whose
    outputs would share a name are refused, naming both."""
    from pointcrack3d.detect import detection_outputs
    from pointcrack3d.errors import BadInputError
    from pointcrack3d.io import WRITE_FORMATS, format_of
    from pointcrack3d.io._common import check_input_path

    plans, owner = [], {}
    for scan in args.scans:
        src = check_input_path(scan)
        format_of(src)
        suffix = "." + args.format.lstrip(".") if args.format else src.suffix.lower()
        if suffix == ".e57":  # E57 is read-only: write the labelled cloud as PLY
            suffix = ".ply"
        outputs = detection_outputs(Path(args.out), src.stem, suffix)
        if format_of(outputs["cloud"]) not in WRITE_FORMATS:
            raise BadInputError(
                outputs["cloud"], f"cannot write this format; writable: {list(WRITE_FORMATS)}"
            )
        for target in outputs.values():
            key = target.resolve()
            if key in owner:
                raise BadInputError(
                    scan,
                    f"its outputs would overwrite those of {owner[key]} ({target}); "
                    "detect them into different folders or rename one",
                )
            owner[key] = scan
        # The configuration is written last: without it, a scan's outputs are the remains of
        # a run that was stopped, which this run completes.
        complete = outputs["config"].exists()
        check_outputs(outputs.values(), args.overwrite or not complete)
        plans.append((scan, outputs, complete))
    return plans


def _remove_stale(outputs: dict) -> None:
    """Remove the temporary files a stopped run left beside these outputs."""
    for target in outputs.values():
        for stale in target.parent.glob(f".{glob.escape(target.name)}.*.part*"):
            stale.unlink(missing_ok=True)


def _check_storable(cloud, target: Path) -> None:
    """Refuse, before the network runs, to write points with NaN or infinite coordinates to
    a format that cannot store them (LAS / LAZ)."""
    from pointcrack3d.errors import BadInputError

    n_bad = cloud.meta.get("nonfinite", 0)
    if n_bad and target.suffix.lower() in (".las", ".laz"):
        raise BadInputError(
            cloud.meta.get("path"),
            f"{n_bad} points have NaN or infinite coordinates, which {target.suffix} output "
            "cannot store; choose --format ply, pcd, xyz or npz",
        )


def _report(scan: str, outputs, n_points, n_nonfinite, cracks, n_crack, timings) -> None:
    print(
        f"{scan}: {n_points} points, {len(cracks)} cracks ({n_crack} crack points) -> "
        f"{outputs['cloud']}"
    )
    if n_nonfinite:
        print(
            f"  {n_nonfinite} points with NaN or infinite coordinates kept as they "
            "were, with crack_prob NaN and crack_id 0"
        )
    print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items()))
    for crack in cracks[:10]:
        print(
            f"  crack {crack.id}: {crack.n_points} points, length {crack.length_m:.2f} m, "
            f"width mean {crack.width_mean_m * 100:.1f} cm, max {crack.width_max_m * 100:.1f}"
            f" cm, trend {crack.trend_deg:.0f}°, plunge {crack.plunge_deg:.0f}°"
        )
    if len(cracks) > 10:
        print(f"  ... {len(cracks) - 10} more in {outputs['csv']}")


def _cmd_detect(args: argparse.Namespace) -> int:
    from pointcrack3d.config import save_config
    from pointcrack3d.detect import detect_cloud, resolve_device, resolved_config, write_detection
    from pointcrack3d.model.file import load_model, model_path
    from pointcrack3d.stream import dask_client, parse_size

    config = resolve_config(args)
    plans = _plan(args)
    memory_limit = parse_size(args.memory_limit)
    path = model_path(args.model)
    bundle = load_model(path, device=resolve_device(config.detect.device))
    # Bad detection values are refused here, before any network time or file.
    config = replace(config, detect=resolved_config(config.detect, bundle))
    forced = args.block_size is not None or args.workers or args.dask
    if forced and getattr(bundle.model, "pointwise", False):
        from pointcrack3d.errors import ConfigError

        raise ConfigError("--block-size, --workers and --dask run network models; "
                          f"{path} is a baseline, which runs whole scans")  # fmt: skip
    client = dask_client(args.dask, args.workers)
    try:
        for scan, outputs, complete in plans:
            _remove_stale(outputs)
            if not complete and any(p.exists() for p in outputs.values()):
                print(f"{scan}: completing the outputs a stopped run left in "
                      f"{outputs['cloud'].parent}")  # fmt: skip
            overwrite = args.overwrite or not complete
            if forced or _too_big(scan, memory_limit, bundle):
                result = _detect_blocks(scan, args, bundle, config, outputs, memory_limit,
                                        client, overwrite)  # fmt: skip
            else:
                t0 = time.perf_counter()
                cloud = read_input(scan, args, nonfinite="keep")  # a row for every input point
                t_read = time.perf_counter() - t0
                _check_storable(cloud, outputs["cloud"])
                detection = detect_cloud(cloud, bundle, config.detect,
                                         progress=not args.no_progress)  # fmt: skip
                t0 = time.perf_counter()
                write_detection(cloud, detection, outputs, overwrite=overwrite)
                timings = {"read": t_read, **detection.timings,
                           "write": time.perf_counter() - t0}  # fmt: skip
                n_crack = int((detection.crack_ids > 0).sum())
                result = (len(cloud), cloud.meta.get("nonfinite", 0), detection.cracks,
                          n_crack, timings)  # fmt: skip
            save_config(config, outputs["config"])  # last: the scan's outputs are complete
            _report(scan, outputs, *result)
    finally:
        if client is not None:
            client.close()
    print(f"model: {path}; configuration of each scan: NAME.cracks.config.yaml")
    return 0


def _too_big(scan: str, memory_limit: int, bundle) -> bool:
    """Whether a whole-scan run of ``scan`` would pass ``memory_limit`` (its point count from
    the file's header; a file without one is run whole)."""
    from pointcrack3d.io.chunks import point_count
    from pointcrack3d.stream import estimated_whole_bytes

    n = point_count(scan)
    big = n is not None and estimated_whole_bytes(n, bundle.features or ()) > memory_limit
    if big and getattr(bundle.model, "pointwise", False):
        print(f"{scan}: a baseline runs whole scans; this one may pass the memory limit")
        return False
    return big


def _detect_blocks(scan, args, bundle, config, outputs, memory_limit, client, overwrite):
    from pointcrack3d.stream import detect_file

    result = detect_file(
        scan,
        bundle,
        config.detect,
        outputs,
        memory_limit=memory_limit,
        block_size=args.block_size,
        client=client,
        overwrite=overwrite,
        progress=not args.no_progress,
        mapping=input_mapping(args),
        output_format=args.format,
    )
    where = "on Dask workers" if client is not None else "one after another"
    print(f"{scan}: {result.n_blocks} blocks of {result.side_m:g} m, {where}")
    n_crack = sum(c.n_points for c in result.cracks)
    return result.n_points, result.n_nonfinite, result.cracks, n_crack, result.timings


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pointcrack3d.config import DetectionParams
    from pointcrack3d.errors import BadInputError
    from pointcrack3d.evaluate import (
        evaluate_clouds,
        metrics_markdown,
        read_true_lengths,
        read_true_widths,
    )

    if not 0 < args.alpha <= 1:
        raise BadInputError(None, f"--alpha must be in (0, 1], got {args.alpha!r}")
    if not args.wide > 0:
        raise BadInputError(None, f"--wide must be > 0 metres, got {args.wide!r}")
    threshold = resolve_config(args).detect.threshold
    if threshold is None:  # the Δ_H detect used, from the configuration it wrote
        threshold = _detected_threshold(Path(args.clouds[0]))
    tables_given = args.true_widths
    if tables_given is not None and len(tables_given) != len(args.clouds):
        raise BadInputError(
            None, f"--true-widths: {len(tables_given)} table(s) for {len(args.clouds)} cloud(s)"
        )
    true_widths = [read_true_widths(t) for t in tables_given] if tables_given else None
    true_lengths = [read_true_lengths(t) for t in tables_given] if tables_given else None
    clouds = [read_input(path, args) for path in args.clouds]
    rows, tables = evaluate_clouds(
        clouds,
        alpha=args.alpha,
        wide=args.wide,
        threshold=threshold or DetectionParams().threshold,
        true_widths=true_widths,
        true_lengths=true_lengths,
    )
    print(metrics_markdown(rows))
    if args.out:
        _write_scores(args, rows, tables)
    return 0


def _detected_threshold(cloud: Path) -> float | None:
    """The Δ_H in the configuration detect wrote beside a labelled cloud (NAME.cracks.*:
    NAME.cracks.config.yaml, or an older release's detect.config.yaml), None without one."""
    from pointcrack3d.config import load_config
    from pointcrack3d.detect import detection_name

    name = detection_name(cloud) or cloud.stem
    for beside in (
        cloud.parent / f"{name}.cracks.config.yaml",
        cloud.parent / "detect.config.yaml",
    ):
        if beside.is_file():
            return load_config(beside).detect.threshold
    return None


def _write_scores(args: argparse.Namespace, rows: list, tables: list) -> None:
    from pointcrack3d.evaluate import write_real_cracks
    from pointcrack3d.metrics import write_metrics

    many = len(rows) > 1
    stems = [f"{args.out}-{Path(r['cloud']).stem}" if many else args.out for r in rows]
    targets = []  # every target checked before anything is written
    for i, stem in enumerate(stems):
        suffixes = [".md", ".csv", ".json"] + [".real-cracks.csv"] * (i < len(tables))
        targets += [Path(stem + s) for s in suffixes]
    check_outputs(targets, args.overwrite)
    written = []
    for row, stem in zip(rows, stems, strict=True):
        written += write_metrics(row, stem, overwrite=args.overwrite)
    for table, stem in zip(tables, stems, strict=False):  # no table for the pooled row
        written.append(
            write_real_cracks(table, stem + ".real-cracks.csv", overwrite=args.overwrite)
        )
    print("wrote " + ", ".join(str(w) for w in written))


def _cmd_demo(args: argparse.Namespace) -> int:
    from pointcrack3d.demo import run_demo

    summary = run_demo(
        args.out,
        preset=args.preset,
        seed=args.seed,
        model=args.model,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    print(summary)
    return 0


def _add_detect(sub) -> None:
    p = sub.add_parser(
        "detect",
        help="find and measure cracks in scans",
        description="Label every point of each scan with crack_prob and crack_id and measure "
        "each crack. Writes OUTDIR/NAME.cracks.<format>, NAME.cracks.csv / .json (the crack "
        "table), NAME.cracks.geojson / .dxf (the traces) and NAME.cracks.config.yaml (the "
        "configuration it ran with). Detection values not given are the model's; the others "
        "(Δ_p, Δ_S, the gap joining, the split angle, ...) are set with --set detect.KEY=VALUE.",
    )
    p.add_argument("scans", nargs="+", metavar="SCAN", help="scans, any supported format")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder")
    p.add_argument("--model", metavar="FILE", help=MODEL_HELP)
    p.add_argument("--format", metavar="SUFFIX", help="output cloud format, e.g. ply, laz, npz")
    add_config_option(p, "detect.threshold", metavar="P")
    add_config_option(p, "detect.radius", metavar="M")
    add_config_option(p, "detect.min_points", metavar="N")
    add_config_option(p, "detect.stride", metavar="M")
    add_config_option(p, "detect.n_points", "--tile-points", metavar="N")
    add_config_option(p, "detect.descriptor_spacing", metavar="M")
    add_config_option(p, "detect.device", choices=("cpu", "cuda", "auto"))
    p.add_argument(
        "--memory-limit",
        default="4GB",
        metavar="SIZE",
        help="memory for detection, e.g. 4GB, 512MB (default 4GB): a scan whose whole-scan "
        "run would need more is detected block by block, blocks sized to it (clustering and "
        "measuring after the blocks are not bounded by it)",
    )
    p.add_argument(
        "--block-size",
        type=float,
        metavar="M",
        help="detect block by block, blocks of M metres a side (rounded to tile "
        "strides; default: from --memory-limit when a scan needs it)",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="run the blocks on a local Dask cluster of N processes",
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run the blocks on the Dask scheduler at ADDRESS (tcp://host:8786)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_detect)


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score detect's outputs against truth labels",
        description="Point-wise precision / recall / specificity / F1 and the crack-wise "
        "metrics of the paper (cr_det with its overlap α, cr_con, cr_pre, cr_det for wide "
        "cracks) of detect's labelled clouds. Truth comes from the cloud's own label / "
        "instance fields or --labels-file.",
    )
    p.add_argument("clouds", nargs="+", metavar="CLOUD", help="NAME.cracks.* written by detect")
    p.add_argument("--alpha", type=float, default=0.5, help="overlap α of a hit (default 0.5)")
    p.add_argument("--wide", type=float, default=0.03, help="'wide' crack width in m (0.03)")
    p.add_argument(
        "--true-widths",
        nargs="+",
        metavar="TABLE",
        help="take the real cracks' widths (and lengths, where given) from these crack tables "
        "(CSV or JSON with id, width_max_m and optionally length_m; one per CLOUD, in order: "
        "e.g. measured by hand, or synth's STEM.truth.cracks.csv) in place of those measured "
        "on their points",
    )
    add_config_option(p, "detect.threshold", metavar="P",
                      help="Δ_H for the raw point-wise scores (default: the one in "
                      "NAME.cracks.config.yaml beside the cloud)")  # fmt: skip
    p.add_argument(
        "-o",
        "--out",
        metavar="STEM",
        help="write STEM.md, STEM.csv, STEM.json and STEM.real-cracks.csv, one row per real "
        "crack: found or not, the predicted crack matched to it, their lengths and widths side "
        "by side (STEM-NAME.* and STEM-all.* for several)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_evaluate)


def add_parsers(sub) -> None:
    """The ``detect``, ``evaluate`` and ``demo`` subcommands."""
    _add_detect(sub)
    _add_evaluate(sub)
    p = sub.add_parser(
        "demo",
        help="simulate a scan, detect its cracks, score and picture the result",
        description="Make a synthetic cracked-rock scan, run detect with the shipped model, "
        "evaluate against the known cracks and draw the result (TP blue, FN red, FP cyan).",
    )
    p.add_argument("out", metavar="OUTDIR", help="output folder")
    p.add_argument("--preset", default="train",
                   help="synthetic preset: train (the default, ~0.3 M points, 15 cracks), tiny or "
                   "benchmark")  # fmt: skip
    p.add_argument("--seed", type=int, default=2026, help="seed of the synthetic scan")
    p.add_argument("--model", metavar="FILE", help=MODEL_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_demo)

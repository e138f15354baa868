"""The ``pointcrack3d`` command line: ``main(argv=None) -> int``.

Exit codes: 0 success, 1 bad input (a :class:`PointCrackError`, printed as one line), 2 usage.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pointcrack3d import __version__
from pointcrack3d.errors import PointCrackError


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the field-mapping flags that every command reading a scan accepts."""
    g = parser.add_argument_group("input field mapping")
    g.add_argument("--intensity-field", metavar="NAME",
                   help="file field to use as intensity (default: intensity, "
                   "scalar_Scalar_field, reflectance, ...; 'none' for none)")  # fmt: skip
    g.add_argument("--label-field", metavar="NAME",
                   help="file field to use as labels (default: label, class, "
                   "classification, scalar_Classification, ...; 'none' for none)")  # fmt: skip
    g.add_argument(
        "--instance-field",
        metavar="NAME",
        help="file field to use as crack instance ids (default: instance, ...)",
    )
    g.add_argument(
        "--labels-file",
        metavar="NPY",
        help=".npy bool/int array with one label per point, in file order",
    )
    g.add_argument(
        "--columns",
        metavar="A,B,...",
        help="column names of an XYZ/TXT/CSV file, e.g. x,y,z,r,g,b,intensity",
    )


def read_input(path: str, args: argparse.Namespace):
    """Read ``path`` with the field mapping given by :func:`add_input_arguments` flags."""
    from pointcrack3d.io import read_cloud

    columns = getattr(args, "columns", None)
    return read_cloud(
        path,
        intensity_field=getattr(args, "intensity_field", None),
        label_field=getattr(args, "label_field", None),
        instance_field=getattr(args, "instance_field", None),
        labels_file=getattr(args, "labels_file", None),
        columns=None if columns is None else [c.strip() for c in columns.split(",")],
    )


def _median_spacing(xyz, sample: int = 100_000) -> float:
    """Median nearest-neighbour distance over a seeded sample of at most ``sample`` points."""
    import numpy as np
    from pykdtree.kdtree import KDTree

    if len(xyz) < 2:
        return float("nan")
    local = xyz - xyz.min(axis=0)
    tree = KDTree(local)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xyz), size=min(sample, len(xyz)), replace=False)
    dist, _ = tree.query(local[pick], k=2)
    return float(np.median(dist[:, 1]))


def _cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    status = 0
    for path in args.files:
        try:
            cloud = read_input(path, args)
        except PointCrackError as exc:
            print(f"pointcrack3d info: error: {exc}", file=sys.stderr)
            status = 1
            continue
        lo, hi = cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)
        fields = ", ".join(f"{k} ({v.dtype})" for k, v in cloud.fields.items()) or "-"
        print(f"{path}")
        print(f"  format     {cloud.meta['format']}")
        print(f"  points     {len(cloud)}")
        for key in ("dropped_nonfinite", "dropped_invalid"):
            if cloud.meta.get(key):
                print(f"  {key} {cloud.meta[key]}")
        print("  bounds min " + " ".join(f"{v:.4f}" for v in lo))
        print("  bounds max " + " ".join(f"{v:.4f}" for v in hi))
        print(f"  spacing    {_median_spacing(cloud.xyz):.6g} (median nearest-neighbour)")
        print(f"  rgb        {'yes' if cloud.rgb is not None else 'no'}")
        print(f"  intensity  {'yes' if cloud.intensity is not None else 'no'}")
        if cloud.labels is not None:
            values, counts = np.unique(cloud.labels, return_counts=True)
            shown = ", ".join(f"{v}: {c}" for v, c in zip(values[:10], counts[:10], strict=True))
            print(f"  labels     yes ({shown})")
        else:
            print("  labels     no")
        if cloud.instance is not None:
            print(f"  instance   yes ({len(np.unique(cloud.instance[cloud.instance > 0]))} ids)")
        print(f"  fields     {fields}")
    return status


def _cmd_convert(args: argparse.Namespace) -> int:
    from pointcrack3d.io import write_cloud

    cloud = read_input(args.input, args)
    out = write_cloud(cloud, args.output, overwrite=args.overwrite, format=args.format)
    print(f"wrote {len(cloud)} points to {out}")
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from pointcrack3d.config import SynthConfig, save_config
    from pointcrack3d.errors import OutputExistsError
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synthetic import DEFAULT_SURVEY_OFFSET, scene_from_config, write_crack_truth

    out = Path(args.output)
    stem = out.with_suffix("")
    tables = [Path(f"{stem}.truth.cracks.csv"), Path(f"{stem}.truth.cracks.json")]
    resolved = Path(f"{stem}.synth.yaml")
    if not args.overwrite:  # fail before simulating if any output exists
        for path in [out, *tables, resolved]:
            if path.exists():
                raise OutputExistsError(path)
    offset = () if args.survey_offset is None else args.survey_offset or DEFAULT_SURVEY_OFFSET
    config = SynthConfig(preset=args.preset, seed=args.seed, kind=args.kind, n_scans=args.scans,
                         n_cracks=args.cracks, spacing=args.spacing,
                         survey_offset=tuple(offset), width_range=args.widths)  # fmt: skip
    scene = scene_from_config(config)
    write_cloud(scene.cloud, out, overwrite=True)
    write_crack_truth(scene, tables[0], tables[1], overwrite=True)
    save_config(config, resolved)
    n_crack = int((scene.cloud.labels > 0).sum())
    print(f"wrote {len(scene.cloud)} points ({n_crack} crack points, {len(scene.cracks)} cracks) "
          f"to {out}; crack table {tables[0]}")  # fmt: skip
    return 0


def _floats(text: str) -> tuple[float, ...]:
    """Comma-separated numbers, or () when any is not a number."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        return ()


def _widths(text: str) -> tuple[float, ...]:
    values = _floats(text)
    if len(values) != 2 or not 0 < values[0] <= values[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected MIN,MAX metres, 0 < MIN <= MAX")
    return values


def _offset(text: str) -> tuple[float, ...]:
    values = _floats(text)
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z, e.g. 512000,7010000,100")
    return values


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="pointcrack3d",
        description="Find, count and measure cracks in LIDAR scans of rock.",
    )
    parser.add_argument("--version", action="version", version=f"pointcrack3d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # --- subcommands: each adds its parser here and sets func=... ---
    synth = sub.add_parser("synth", help="simulate a labelled laser scan of cracked rock",
                           description="Write a simulated scan (labels and instance per point) "
                           "and its crack table (STEM.truth.cracks.csv / .json).")  # fmt: skip
    synth.add_argument("output", metavar="OUT_FILE", help="output cloud (.ply .las .laz .npz ...)")
    synth.add_argument("--preset", choices=("tiny", "train", "benchmark"), default="tiny",
                       help="tiny (<= 50 k points), train (~0.5 M), benchmark (~10 M)")  # fmt: skip
    synth.add_argument("--seed", type=int, default=0, help="seed of every random choice")
    synth.add_argument("--kind", choices=("cliff", "tunnel"), help="scene kind (default cliff)")
    synth.add_argument("--scans", type=int, help="scanner poses merged into one cloud")
    synth.add_argument("--cracks", type=int, help="number of cracks (default: the preset's)")
    synth.add_argument("--spacing", type=float, metavar="M",
                       help="point spacing at the nominal range, metres (default: the preset's, "
                       "e.g. train 0.0035 cliff, 0.006 tunnel); larger samples the rock and its "
                       "cracks more sparsely")  # fmt: skip
    synth.add_argument("--widths", type=_widths, default=(), metavar="MIN,MAX",
                       help="range of the cracks' largest openings, metres (default: the "
                       "preset's, 0.005,0.35 for train); none is drawn wider than MIN or a sixth "
                       "of its crack's length, whichever is larger")  # fmt: skip
    synth.add_argument("--survey-offset", nargs="?", const=(), type=_offset, metavar="X,Y,Z",
                       help="add a survey offset (default 512000,7010000,100)")  # fmt: skip
    synth.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    synth.set_defaults(func=_cmd_synth)
    info = sub.add_parser("info", help="summarise point-cloud files",
                          description="Points, bounds, fields, median point spacing and which of "
                          "colour, intensity and labels each file has.")  # fmt: skip
    info.add_argument("files", nargs="+", metavar="FILE", help="point-cloud files")
    add_input_arguments(info)
    info.set_defaults(func=_cmd_info)
    convert = sub.add_parser("convert", help="convert a point cloud to another format",
                             description="Read IN and write OUT (format from its suffix), "
                             "keeping every point and field.")  # fmt: skip
    convert.add_argument("input", metavar="IN", help="input point-cloud file")
    convert.add_argument("output", metavar="OUT", help="output file (.ply .las .laz .pcd "
                         ".xyz .txt .csv .npz)")  # fmt: skip
    convert.add_argument("--format", help="output format, overriding the suffix")
    convert.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    add_input_arguments(convert)
    convert.set_defaults(func=_cmd_convert)
    _add_train_parser(sub)
    _add_calibrate_parser(sub)
    _add_ensemble_parser(sub)
    _add_detect_parser(sub)
    _add_evaluate_parser(sub)
    _add_demo_parser(sub)
    return parser


# --- train / detect / evaluate / demo ---------------------------------------------------------


def _add_config_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML configuration (see configs/default.yaml)")
    p.add_argument(
        "--set",
        metavar="STAGE.KEY=VALUE",
        action="append",
        default=[],
        help="override one configuration value, e.g. --set detect.radius=0.05 (repeatable)",
    )


def _resolve_config(args: argparse.Namespace, flags: dict[str, str]):
    """Config file, then --set, then the command's own flags (``dest -> stage.key``)."""
    from pointcrack3d.config import apply_overrides, load_config

    config = apply_overrides(load_config(args.config), args.set)
    extra = [
        f"{key}={getattr(args, dest)}"
        for dest, key in flags.items()
        if getattr(args, dest, None) is not None
    ]
    return apply_overrides(config, extra)


def _add_train_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train a crack detector on labelled scans",
        description="Train on labelled scans (labels from a field or --labels-file). Writes "
        "model.safetensors (best validation F1), last.ckpt, log.csv, tb/ and config.yaml "
        "into the run folder.",
    )
    p.add_argument("data", nargs="+", metavar="SCAN", help="labelled scans, any supported format")
    p.add_argument("-o", "--out", required=True, metavar="RUNDIR", help="run folder")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in RUNDIR")
    p.add_argument(
        "--init",
        metavar="MODEL",
        help="fine-tune this model file (e.g. the shipped one) instead of starting from random "
        "weights; its tile, network and feature settings replace the config's",
    )
    p.add_argument("--epochs", type=int, help="overrides train.epochs")
    p.add_argument("--device", help="cpu, cuda or auto (overrides train.device)")
    p.add_argument("--seed", type=int, help="overrides train.seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    from pointcrack3d.config import load_config
    from pointcrack3d.train import train_model

    if args.resume:
        saved = Path(args.out) / "config.yaml"
        if args.config is None and saved.is_file():
            args.config = str(saved)
        config = _resolve_config(args, {"epochs": "train.epochs"})
        if args.config != str(saved) and saved.is_file() and load_config(saved) != config:
            print(
                "note: resuming with a configuration that differs from the run's config.yaml",
                file=sys.stderr,
            )
    else:
        config = _resolve_config(
            args, {"epochs": "train.epochs", "device": "train.device", "seed": "train.seed"}
        )
    clouds = [read_input(path, args) for path in args.data]

    def show(row: dict) -> None:
        print(
            f"epoch {row['epoch']:>4}  loss {row['train_loss']:.4f}  val loss {row['val_loss']:.4f}"
            f"  P {row['val_precision']:.3f}  R {row['val_recall']:.3f}  F1 {row['val_f1']:.3f}"
            f"  {row['seconds']:.1f}s",
            flush=True,
        )

    if args.init and args.resume:
        print("note: --resume continues from the run's own copy of the model it started from")
    best = train_model(
        clouds,
        config,
        args.out,
        resume=args.resume,
        init=None if args.resume else args.init,
        progress=not args.no_progress,
        on_epoch=show,
    )
    print(f"best model: {best}")
    return 0


def _add_descriptor_spacing(p, why: str) -> None:
    p.add_argument(
        "--descriptor-spacing",
        type=float,
        metavar="M",
        help=f"compute the shape descriptors among the points thinned to one per M-metre cube, "
        f"{why} (default: the model's; 0 = every point)",
    )


def _add_calibrate_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="choose a model's detection parameters on labelled scans",
        description="Run a trained model over labelled scans it was not trained on and choose "
        "Δ_H, Δ_r, Δ_n, Δ_S and Δ_p that find the most cracks at the crack precision asked for; "
        "write a copy of the model that detect then uses them from. The network is unchanged.",
    )
    p.add_argument("data", nargs="+", metavar="SCAN", help="labelled scans, any supported format")
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="calibrated model file")
    p.add_argument("--model", metavar="FILE", help="model file (default: the shipped model)")
    p.add_argument(
        "--stride",
        type=float,
        help="tile stride in metres to choose the values at; detect then uses it (default: "
        "the model's, as detect would tile)",
    )
    p.add_argument(
        "--tile-points",
        type=int,
        help="points per tile to choose the values at; detect then uses it (default: the "
        "model's, as detect would tile)",
    )
    p.add_argument(
        "--radius", type=float, help="Δ_r to keep fixed (default: choose among 0.04, 0.03, 0.02)"
    )
    p.add_argument(
        "--min-points", type=int, help="Δ_n to keep fixed (default: choose among 20, 15, 10, 5)"
    )
    p.add_argument(
        "--split-angle",
        type=float,
        metavar="DEG",
        help="trace splitting angle to keep fixed, 0 = off (default: choose among off, 30, 45 "
        "and 60 degrees)",
    )
    p.add_argument(
        "--core-step",
        type=float,
        metavar="STEP",
        help="core splitting step to keep fixed, 0 = off (default: choose between off and 0.1)",
    )
    _add_descriptor_spacing(p, "the copy keeps it")
    p.add_argument(
        "--refine",
        choices=("off", "try", "keep"),
        help="point refiner (train.refine, default off; two or more scans): 'try' fits one and "
        "keeps it if it finds more cracks or as many more precisely, 'keep' keeps it anyway",
    )
    p.add_argument(
        "--min-crack-precision",
        type=float,
        help="crack precision the choice must reach (train.min_crack_precision, 0.5)",
    )
    p.add_argument(
        "--min-point-recall",
        type=float,
        help="point recall the choice must reach where it can (train.min_point_recall, 0)",
    )
    p.add_argument("--device", help="cpu, cuda or auto")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    _add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_calibrate)


def _split_words(angle: float) -> str:
    return f"traces split at {angle:g}°" if angle else "no trace splitting"


def _core_words(step: float) -> str:
    return f"cores split every {step:g}" if step else "no core splitting"


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from pointcrack3d.errors import OutputExistsError
    from pointcrack3d.model_file import default_model_path, load_model, save_model
    from pointcrack3d.predict import resolve_device
    from pointcrack3d.train import calibrate_model

    config = _resolve_config(
        args,
        {
            "stride": "detect.stride",
            "tile_points": "detect.n_points",
            "radius": "detect.radius",
            "min_points": "detect.min_points",
            "split_angle": "detect.split_angle",
            "core_step": "detect.core_step",
            "descriptor_spacing": "detect.descriptor_spacing",
            "min_crack_precision": "train.min_crack_precision",
            "min_point_recall": "train.min_point_recall",
            "refine": "train.refine",
            "device": "detect.device",
        },
    )
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise OutputExistsError(out)
    model_path = Path(args.model) if args.model else default_model_path()
    bundle = load_model(model_path, device=resolve_device(config.detect.device))
    clouds = [read_input(path, args) for path in args.data]
    calibrated = calibrate_model(bundle, clouds, config)
    save_model(calibrated, out, overwrite=args.overwrite)
    meta, scores = calibrated.meta, calibrated.meta["calibration"]
    stride = meta.get("stride", bundle.tile.size)
    n_points = meta.get("n_points", bundle.tile.n_points)
    print(
        f"Δ_H {meta['threshold']:.2f}, Δ_r {meta['radius']:.2f} m, Δ_n {meta['min_points']}, "
        f"Δ_S {meta['seed_threshold']:.2f}, Δ_p {meta['min_mean_prob']:.2f}, "
        f"{_split_words(meta.get('split_angle', 0.0))}, "
        f"{_core_words(meta.get('core_step', 0.0))} at stride "
        f"{stride:g} m, {n_points} points per tile: "
        f"cr_det {scores['cr_det']:.3f}"
        f", cr_pre {scores['cr_pre']:.3f}, point recall {scores['recall']:.3f} on "
        f"{scores['val_cracks']} cracks"
    )
    for name, key, got in (
        ("crack precision", "min_crack_precision", scores["cr_pre"]),
        ("point recall", "min_point_recall", scores["recall"]),
    ):
        if got < scores.get(key, 0.0):
            print(f"no choice reached the {name} asked for ({scores[key]:g})")
    verdict = scores.get("refiner", "off")
    other = scores.get("without_refiner", scores.get("with_refiner"))
    if other is not None:
        side = "without" if "without_refiner" in scores else "with"
        verdict += (
            f"; {side} it: cr_det {other['cr_det']:.3f}, cr_pre {other['cr_pre']:.3f}, "
            f"point recall {other['recall']:.3f}"
        )
    print(f"point refiner {verdict}")
    print(f"calibrated model: {out}")
    return 0


def _add_ensemble_parser(sub) -> None:
    p = sub.add_parser(
        "ensemble",
        help="join networks into one model that averages their probabilities",
        description="Write one model file whose detection averages the crack probabilities of "
        "the networks of MODEL... (same features, feature scaling and tiling, e.g. fine-tuned "
        "from one model with train --init). The detection values are the first model's: "
        "calibrate the ensemble before use.",
    )
    p.add_argument("models", nargs="+", metavar="MODEL", help="model files")
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="ensemble model file")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    p.set_defaults(func=_cmd_ensemble)


def _cmd_ensemble(args: argparse.Namespace) -> int:
    from pointcrack3d.errors import OutputExistsError
    from pointcrack3d.model_file import ensemble_models, save_model

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise OutputExistsError(out)
    bundle = ensemble_models(args.models)
    save_model(bundle, out, overwrite=args.overwrite)
    print(
        f"ensemble of {len(bundle.networks)} networks: {out} (detection values of "
        f"{Path(args.models[0]).name}'s network alone: calibrate it before use)"
    )
    return 0


def _add_detect_parser(sub) -> None:
    p = sub.add_parser(
        "detect",
        help="find and measure cracks in scans",
        description="Label every point of each scan with crack_prob and crack_id and measure "
        "each crack. Writes OUTDIR/NAME.cracks.<format>, NAME.cracks.csv, NAME.cracks.json and "
        "detect.config.yaml.",
    )
    p.add_argument("scans", nargs="+", metavar="SCAN", help="scans, any supported format")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder")
    p.add_argument("--model", metavar="FILE", help="model file (default: the shipped model)")
    p.add_argument("--format", metavar="SUFFIX", help="output cloud format, e.g. ply, laz, npz")
    p.add_argument(
        "--threshold", type=float, help="Δ_H, crack probability threshold (default: the model's)"
    )
    p.add_argument(
        "--radius", type=float, help="Δ_r, clustering distance in metres (default: the model's)"
    )
    p.add_argument(
        "--min-points",
        type=int,
        help="Δ_n, smallest crack in points (default: the model's; 20 for a model without one)",
    )
    p.add_argument(
        "--min-mean-prob",
        type=float,
        help="Δ_p, smallest mean crack probability of a crack (default: the model's; 0 = off)",
    )
    p.add_argument(
        "--seed-threshold",
        type=float,
        help="Δ_S: link only points at or above it into cracks, the other crack points join "
        "the nearest (default: the model's; at or below Δ_H = off)",
    )
    p.add_argument(
        "--split-angle",
        type=float,
        metavar="DEG",
        help="split cracks where traces cross or meet at more than DEG degrees (default: the "
        "model's; 0 = off)",
    )
    p.add_argument(
        "--core-step",
        type=float,
        metavar="STEP",
        help="split cracks at their cores of higher crack probability, searched every STEP "
        "above Δ_S (default: the model's; 0 = off)",
    )
    p.add_argument(
        "--stride", type=float, help="tile stride in metres (default: the model's, else tile size)"
    )
    p.add_argument(
        "--tile-points",
        type=int,
        help="points per tile seen by the network (default: the model's; more: finer cracks, "
        "slower)",
    )
    _add_descriptor_spacing(p, "for a scan much denser than the model's training scans")
    p.add_argument(
        "--no-refine",
        dest="refine",
        action="store_const",
        const=False,
        help="the network's probabilities without the model's point refiner, if it has one",
    )
    p.add_argument("--batch-size", type=int, help="tiles per network call")
    p.add_argument("--device", help="cpu, cuda or auto")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_detect)


def _cmd_detect(args: argparse.Namespace) -> int:
    import time
    from dataclasses import replace

    from pointcrack3d.cluster import check_cluster_values
    from pointcrack3d.config import save_config
    from pointcrack3d.errors import OutputExistsError
    from pointcrack3d.io import format_of
    from pointcrack3d.io._common import check_input_path
    from pointcrack3d.model_file import default_model_path, load_model
    from pointcrack3d.predict import (
        detect_cloud,
        detection_outputs,
        resolve_detect_config,
        resolve_device,
        write_detection,
    )

    config = _resolve_config(
        args,
        {
            "threshold": "detect.threshold",
            "radius": "detect.radius",
            "min_points": "detect.min_points",
            "min_mean_prob": "detect.min_mean_prob",
            "seed_threshold": "detect.seed_threshold",
            "split_angle": "detect.split_angle",
            "core_step": "detect.core_step",
            "stride": "detect.stride",
            "tile_points": "detect.n_points",
            "descriptor_spacing": "detect.descriptor_spacing",
            "refine": "detect.refine",
            "batch_size": "detect.batch_size",
            "device": "detect.device",
        },
    )
    out = Path(args.out)
    plans = []
    for scan in args.scans:
        src = check_input_path(scan)  # every scan checked before any work starts
        format_of(src)
        suffix = "." + args.format.lstrip(".") if args.format else src.suffix.lower()
        if suffix == ".e57":  # E57 is read-only: write the labelled cloud as PLY
            suffix = ".ply"
        outputs = detection_outputs(out, src.stem, suffix)
        if not args.overwrite:
            for path in outputs.values():
                if path.exists():
                    raise OutputExistsError(path)
        plans.append((scan, outputs))
    model_path = Path(args.model) if args.model else default_model_path()
    bundle = load_model(model_path, device=resolve_device(config.detect.device))
    config = replace(config, detect=resolve_detect_config(config.detect, bundle))
    dc = config.detect  # refused before any network time or file
    check_cluster_values(
        dc.threshold,
        dc.min_points,
        dc.min_mean_prob,
        dc.seed_threshold,
        dc.split_angle,
        dc.core_step,
        radius=dc.radius,
    )
    out.mkdir(parents=True, exist_ok=True)
    resolved = out / "detect.config.yaml"
    save_config(config, resolved)
    for scan, outputs in plans:
        t0 = time.perf_counter()
        cloud = read_input(scan, args)
        t_read = time.perf_counter() - t0
        detection = detect_cloud(cloud, bundle, config.detect, progress=not args.no_progress)
        t0 = time.perf_counter()
        write_detection(cloud, detection, outputs, overwrite=args.overwrite)
        t_write = time.perf_counter() - t0
        timings = {"read": t_read, **detection.timings, "write": t_write}
        n_crack = int((detection.crack_ids > 0).sum())
        print(
            f"{scan}: {len(cloud)} points, {len(detection.cracks)} cracks "
            f"({n_crack} crack points) -> {outputs['cloud']}"
        )
        print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items()))
        for crack in detection.cracks[:10]:
            print(
                f"  crack {crack.id}: {crack.n_points} points, length {crack.length_m:.2f} m, "
                f"width mean {crack.width_mean_m * 100:.1f} cm, max {crack.width_max_m * 100:.1f}"
                f" cm, trend {crack.trend_deg:.0f}°, plunge {crack.plunge_deg:.0f}°"
            )
        if len(detection.cracks) > 10:
            print(f"  ... {len(detection.cracks) - 10} more in {outputs['csv']}")
    print(f"model: {model_path}; configuration: {resolved}")
    return 0


def _add_evaluate_parser(sub) -> None:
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
        help="judge which real cracks are wide by these crack tables' width_max_m (CSV or "
        "JSON with id and width_max_m; one per CLOUD, in order: e.g. widths measured by hand, "
        "or synth's STEM.truth.cracks.csv) in place of the widths measured on their points",
    )
    p.add_argument(
        "--threshold",
        type=float,
        help="Δ_H for the raw point-wise scores (default: detect.config.yaml beside the cloud)",
    )
    p.add_argument(
        "-o",
        "--out",
        metavar="STEM",
        help="write STEM.md, STEM.csv, STEM.json and STEM.real-cracks.csv, one row per real "
        "crack: found or not, points per metre of trace (STEM-NAME.* and STEM-all.* for several)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    _add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pointcrack3d.config import PAPER_THRESHOLD, load_config
    from pointcrack3d.errors import BadInputError, OutputExistsError
    from pointcrack3d.evaluate import (
        evaluate_clouds,
        metrics_markdown,
        read_true_widths,
        write_real_cracks,
    )
    from pointcrack3d.metrics import write_metrics

    config = _resolve_config(args, {"threshold": "detect.threshold"})
    threshold = config.detect.threshold
    if threshold is None:  # the Δ_H detect used, from the configuration it wrote
        beside = Path(args.clouds[0]).parent / "detect.config.yaml"
        threshold = load_config(beside).detect.threshold if beside.is_file() else None
    tables_given = args.true_widths
    if tables_given is not None and len(tables_given) != len(args.clouds):
        raise BadInputError(
            None, f"--true-widths: {len(tables_given)} table(s) for {len(args.clouds)} cloud(s)"
        )
    true_widths = [read_true_widths(t) for t in tables_given] if tables_given else None
    clouds = [read_input(path, args) for path in args.clouds]
    rows, tables = evaluate_clouds(
        clouds,
        alpha=args.alpha,
        wide=args.wide,
        threshold=threshold or PAPER_THRESHOLD,
        true_widths=true_widths,
    )
    print(metrics_markdown(rows))
    if args.out:
        many = len(rows) > 1
        stems = [f"{args.out}-{Path(r['cloud']).stem}" if many else args.out for r in rows]
        if not args.overwrite:  # every target checked before anything is written
            for i, stem in enumerate(stems):
                suffixes = [".md", ".csv", ".json"] + [".real-cracks.csv"] * (i < len(tables))
                for path in (Path(stem + s) for s in suffixes):
                    if path.exists():
                        raise OutputExistsError(path)
        written = []
        for row, stem in zip(rows, stems, strict=True):
            written += write_metrics(row, stem, overwrite=args.overwrite)
        for table, stem in zip(tables, stems, strict=False):  # no table for the pooled row
            written.append(write_real_cracks(table, stem + ".real-cracks.csv",
                                             overwrite=args.overwrite))  # fmt: skip
        print("wrote " + ", ".join(str(w) for w in written))
    return 0


def _add_demo_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="simulate a scan, detect its cracks, score and picture the result",
        description="Make a synthetic cracked-rock scan, run detect with the shipped model, "
        "evaluate against the known cracks and draw the result (TP blue, FN red, FP cyan).",
    )
    p.add_argument("out", metavar="OUTDIR", help="output folder")
    p.add_argument("--preset", default="tiny", help="synthetic preset (tiny, train, benchmark)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the synthetic scan")
    p.add_argument("--model", metavar="FILE", help="model file (default: the shipped model)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_demo)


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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the exit code instead of raising."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or usage error (2)
        return int(exc.code or 0)
    try:
        return int(args.func(args) or 0)
    except PointCrackError as exc:
        print(f"pointcrack3d {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"pointcrack3d {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which has exited
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())

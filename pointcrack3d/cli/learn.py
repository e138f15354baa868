"""Commands that learn from labelled scans: ``train`` and ``calibrate``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pointcrack3d.cli.options import (
    MODEL_HELP,
    add_config_arguments,
    add_config_option,
    add_input_arguments,
    check_outputs,
    read_input,
    resolve_config,
    writable_folder,
)


def _cmd_train(args: argparse.Namespace) -> int:
    from pointcrack3d.config import load_config
    from pointcrack3d.errors import BadInputError
    from pointcrack3d.train import train_model

    saved = Path(args.out) / "config.yaml"
    if args.resume and args.config is None and saved.is_file():
        args.config = str(saved)
    config = resolve_config(args)
    if args.resume and args.config != str(saved) and saved.is_file():
        if load_config(saved) != config:
            print(
                "note: resuming with a configuration that differs from the run's config.yaml",
                file=sys.stderr,
            )
    clouds = [read_input(path, args) for path in args.data]

    def show(row: dict) -> None:
        print(
            f"epoch {row['epoch']:>4}  loss {row['train_loss']:.4f}  val loss {row['val_loss']:.4f}"
            f"  P {row['val_precision']:.3f}  R {row['val_recall']:.3f}  F1 {row['val_f1']:.3f}"
            f"  {row['seconds']:.1f}s",
            flush=True,
        )

    if args.kind != "network":
        from pointcrack3d.baselines import train_baseline

        if args.init or args.resume:
            raise BadInputError(None, "--init and --resume apply to --kind network only")
        check_outputs([Path(args.out) / "model.safetensors"], False)
        print(f"model: {train_baseline(clouds, config, args.out, args.kind)}")
        return 0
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


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from pointcrack3d.calibrate import calibrate_model
    from pointcrack3d.detect import resolve_device
    from pointcrack3d.model.file import load_model, save_model

    config = resolve_config(args)
    out = Path(args.out)
    check_outputs([out], args.overwrite)
    bundle = load_model(args.model, device=resolve_device(config.detect.device))
    clouds = [read_input(path, args) for path in args.data]
    calibrated = calibrate_model(bundle, clouds, config)
    save_model(calibrated, out, overwrite=args.overwrite)
    p, scores = calibrated.detection, calibrated.meta["calibration"]
    print(f"{detection_text(p)} at stride {p.stride or bundle.tile.size:g} m, "
          f"{p.n_points or bundle.tile.n_points} points per tile")  # fmt: skip
    print(
        f"on {scores['val_cracks']} cracks: cr_det {scores['cr_det']:.3f}, cr_con "
        f"{scores['cr_con']:.3f}, cr_pre {scores['cr_pre']:.3f}, point F1 "
        f"{scores['point_f1']:.3f} (best single threshold {scores['best_threshold_f1']:.3f})"
    )
    if scores["point_f1"] < scores["best_threshold_f1"] - scores["point_f1_slack"]:
        print(f"no choice kept the point F1 within {scores['point_f1_slack']:g} of the best")
    print(f"calibrated model: {out}")
    return 0


def _cmd_crossval(args: argparse.Namespace) -> int:
    from pointcrack3d.crossval import crossval, table_markdown

    config = resolve_config(args)
    writable_folder(Path(args.out))
    clouds = [read_input(path, args) for path in args.data]

    def show(row: dict) -> None:
        print(
            f"fold {row['fold']} {Path(row['scan']).name}: P {row['precision']:.3f} R "
            f"{row['recall']:.3f} F1 {row['f1']:.3f} (one best threshold: "
            f"{row['best_threshold_f1']:.3f}), {row['n_pred']} cracks for {row['n_true']}, "
            f"cr_det {row['cr_det']:.2f}",
            flush=True,
        )

    rows = crossval(clouds, config, args.out, kind=args.kind, init=args.init,
                    progress=not args.no_progress, on_fold=show)  # fmt: skip
    table = table_markdown(rows)
    (Path(args.out) / "crossval.md").write_text(table + "\n")
    print(table)
    print(f"table: {Path(args.out) / 'crossval.csv'}")
    return 0


def detection_text(p) -> str:
    """Detection values in a line."""
    split = f"traces split at {p.split_angle:g}°" if p.split_angle else "no trace splitting"
    join = f"gaps to {p.join_gap:g} m joined" if p.join_gap else "no gap joining"
    seed = f"Δ_S {p.seed_threshold:.2f}" if p.seed_threshold else "no seeded growth"
    faint = f"Δ_p {p.min_mean_prob:.2f}" if p.min_mean_prob else "no Δ_p"
    return (
        f"Δ_H {p.threshold:.2f}, Δ_r {p.radius:.2f} m, Δ_n {p.min_points}, "
        f"{seed}, {faint}, {join}, {split}"
    )


def add_parsers(sub) -> None:
    """The ``train`` and ``calibrate`` subcommands."""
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
    _add_training_options(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser(
        "crossval",
        help="leave-one-scan-out cross-validation on labelled scans",
        description="For each scan: train on all the others (as train does, same options), "
        "detect the held-out scan with the values training chose, and score it. Writes each "
        "fold's model and scores under DIR/fold-N-NAME/ and the per-scan table as "
        "DIR/crossval.csv and crossval.md; a stopped run goes on from its first unfinished fold.",
    )
    p.add_argument("data", nargs="+", metavar="SCAN", help="labelled scans, at least two")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--init", metavar="MODEL", help="fine-tune this model file in every fold")
    _add_training_options(p)
    p.set_defaults(func=_cmd_crossval)

    p = sub.add_parser(
        "calibrate",
        help="choose a model's detection values on labelled scans",
        description="Run a trained model over labelled scans it was not trained on and choose "
        "Δ_H, Δ_r, the gap joining, Δ_S, Δ_n, Δ_p and the trace splitting angle with the best "
        "crack score (cr_det, cr_con and cr_pre together) that keep the point F1 near the best "
        "single threshold's; write a copy of the model that detect then uses them from. "
        "The network is unchanged. A value given below is kept fixed.",
    )
    p.add_argument("data", nargs="+", metavar="SCAN", help="labelled scans, any supported format")
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="calibrated model file")
    p.add_argument("--model", metavar="FILE", help=MODEL_HELP)
    add_config_option(
        p,
        "detect.radius",
        metavar="M",
        help="Δ_r to keep fixed (default: choose among 0.04, 0.03, 0.02)",
    )
    add_config_option(
        p,
        "detect.min_points",
        metavar="N",
        help="Δ_n to keep fixed (default: choose among 20, 10, 5, 50 and 100)",
    )
    add_config_option(p, "detect.split_angle", metavar="DEG",
                      help="trace splitting angle to keep fixed, 0 = off (default: choose among "
                      "off, 30, 45 and 60 degrees)")  # fmt: skip
    add_config_option(p, "detect.stride", metavar="M")
    add_config_option(p, "detect.n_points", "--tile-points", metavar="N")
    add_config_option(p, "detect.descriptor_spacing", metavar="M")
    add_config_option(p, "detect.join_gap", metavar="M",
                      help="gap joining's widest gap to keep fixed, 0 = off (default: choose "
                      "among off, 0.1 and 0.2 m)")  # fmt: skip
    add_config_option(p, "train.point_f1_slack", metavar="F")
    add_config_option(p, "detect.device", choices=("cpu", "cuda", "auto"))
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    add_config_arguments(p)
    add_input_arguments(p)
    p.set_defaults(func=_cmd_calibrate)


def _add_training_options(p) -> None:
    """The options ``train`` and ``crossval`` share: what to train, the training values that
    have flags of their own, the configuration and the input field mapping."""
    p.add_argument(
        "--kind",
        choices=("network", "gbm", "mpfh"),
        default="network",
        help="what to train: the PointConv network (default), or a baseline: gradient "
        "boosting on hand-made point features (needs scikit-learn: pointcrack3d[baselines]) "
        "or the paper's MPFH (point feature histograms and RGB, a small neural network)",
    )
    add_config_option(p, "train.epochs", metavar="N")
    add_config_option(p, "train.device", choices=("cpu", "cuda", "auto"))
    add_config_option(p, "train.seed", metavar="N")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_config_arguments(p)
    add_input_arguments(p)

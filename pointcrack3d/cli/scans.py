"""Commands on scans themselves: ``info``, ``convert`` and ``synth``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pointcrack3d.cli.options import (
    add_config_option,
    add_input_arguments,
    check_outputs,
    read_input,
)
from pointcrack3d.errors import PointCrackError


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


def _ranges(values, names) -> str:
    """'no', or each column's range and its 1st-99th percentiles."""
    import numpy as np

    if values is None:
        return "no"
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    parts = []
    for name, col in zip(names, values.T, strict=True):
        lo, p1, p99, hi = np.nanpercentile(col, [0, 1, 99, 100])
        parts.append(f"{name} {lo:.4g} to {hi:.4g} (1-99%: {p1:.4g} to {p99:.4g})".strip())
    return "yes: " + "; ".join(parts)


def _describe(path: str, cloud) -> None:
    import numpy as np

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
    print(f"  rgb        {_ranges(cloud.rgb, ('red', 'green', 'blue'))}")
    print(f"  intensity  {_ranges(cloud.intensity, ('',))}")
    if cloud.labels is not None:
        values, counts = np.unique(cloud.labels, return_counts=True)
        shown = ", ".join(f"{v}: {c}" for v, c in zip(values[:10], counts[:10], strict=True))
        print(f"  labels     yes ({shown})")
    else:
        print("  labels     no")
    if cloud.instance is not None:
        print(f"  instance   yes ({len(np.unique(cloud.instance[cloud.instance > 0]))} ids)")
    print(f"  fields     {fields}")


def _describe_model(path: str) -> None:
    """A model file: its kind, features, per-scan rule, training range of each feature column
    and detection values (to set beside a scan's ranges)."""
    from pointcrack3d.features import FeatureNormalizer, column_names
    from pointcrack3d.model.file import load_model, model_path

    bundle = load_model(path)
    print(f"{model_path(path)}")
    print(f"  kind       {bundle.model.hparams.get('kind', 'network')}")
    print(f"  features   {', '.join(bundle.features) or '-'}")
    if bundle.features and not getattr(bundle.model, "pointwise", False):
        norm = FeatureNormalizer.from_dict(bundle.normalizer)
        print(f"  per-scan   {norm.scan_scaling}")
        names = column_names(bundle.features)
        for name, lo, hi in zip(names, norm.low, norm.high, strict=True):
            print(f"  trained on {name} {lo:.4g} to {hi:.4g}")
    if bundle.detection is not None:
        from pointcrack3d.cli.learn import detection_text

        print(f"  detection  {detection_text(bundle.detection)}")
    trained = bundle.meta.get("trained_on")
    if trained:
        print(f"  scans      {len(trained)} ({', '.join(Path(t).name for t in trained[:4])}"
              f"{', ...' if len(trained) > 4 else ''})")  # fmt: skip


def _cmd_info(args: argparse.Namespace) -> int:
    from pointcrack3d.model.file import model_path

    status = 0
    for path in args.files:
        try:
            if model_path(path).suffix.lower() == ".safetensors":  # a file, or a shipped name
                _describe_model(path)
                continue
            cloud = read_input(path, args)
        except PointCrackError as exc:
            print(f"pointcrack3d info: error: {exc}", file=sys.stderr)
            status = 1
            continue
        _describe(path, cloud)
    return status


def _cmd_convert(args: argparse.Namespace) -> int:
    from pointcrack3d.io import format_of, write_cloud

    check_outputs([Path(args.output)], args.overwrite)  # before reading
    # Points with NaN / infinite coordinates are kept where the output can store them.
    las = format_of(args.output, args.format) in ("las", "laz")
    cloud = read_input(args.input, args, nonfinite="drop" if las else "keep")
    out = write_cloud(cloud, args.output, overwrite=args.overwrite, format=args.format)
    print(f"wrote {len(cloud)} points to {out}")
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from pointcrack3d.cli.options import apply_options
    from pointcrack3d.config import Config, save_config
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synth import scene_from_config, write_crack_truth

    config = apply_options(Config(), args).synth
    out = Path(args.output)
    stem = out.with_suffix("")
    tables = [Path(f"{stem}.truth.cracks.csv"), Path(f"{stem}.truth.cracks.json")]
    resolved = Path(f"{stem}.synth.yaml")
    check_outputs([out, *tables, resolved], args.overwrite)  # before simulating
    if config.panels > 1:
        from pointcrack3d.synth.panels import write_panels

        n, n_crack, k = write_panels(config, config.panels, out, tables, overwrite=True)
        save_config(config, resolved)
        print(f"wrote {n} points ({n_crack} crack points, {k} cracks, {config.panels} panels) "
              f"to {out}; crack table {tables[0]}")  # fmt: skip
        return 0
    scene = scene_from_config(config)
    write_cloud(scene.cloud, out, overwrite=True)
    write_crack_truth(scene, tables[0], tables[1], overwrite=True)
    save_config(config, resolved)
    n_crack = int((scene.cloud.labels > 0).sum())
    print(f"wrote {len(scene.cloud)} points ({n_crack} crack points, {len(scene.cracks)} cracks) "
          f"to {out}; crack table {tables[0]}")  # fmt: skip
    return 0


def add_parsers(sub) -> None:
    """The ``synth``, ``info`` and ``convert`` subcommands."""
    from pointcrack3d.synth import DEFAULT_SURVEY_OFFSET, KINDS, PRESETS
    from pointcrack3d.synth.recipes import INTENSITY_UNITS, MATERIALS

    synth = sub.add_parser("synth", help="simulate a labelled laser scan of cracked rock",
                           description="Write a simulated scan (labels and instance per point) "
                           "and its crack table (STEM.truth.cracks.csv / .json).")  # fmt: skip
    synth.add_argument("output", metavar="OUT_FILE", help="output cloud (.ply .las .laz .npz ...)")
    add_config_option(synth, "synth.preset", choices=PRESETS,
                      help="tiny (<= 50 k points), train (~0.5 M), benchmark (~10 M)")  # fmt: skip
    add_config_option(synth, "synth.seed")
    add_config_option(synth, "synth.kind", choices=KINDS)
    add_config_option(synth, "synth.n_scans", "--scans", metavar="N")
    add_config_option(synth, "synth.n_cracks", "--cracks", metavar="N")
    add_config_option(synth, "synth.spacing", metavar="M")
    add_config_option(synth, "synth.width_range", "--widths", metavar="MIN,MAX")
    add_config_option(synth, "synth.material", choices=MATERIALS)
    add_config_option(synth, "synth.intensity_units", choices=INTENSITY_UNITS)
    add_config_option(synth, "synth.n_veins", "--veins", metavar="N")
    add_config_option(synth, "synth.range_noise", metavar="M")
    add_config_option(synth, "synth.panels", metavar="N")
    default = ",".join(f"{v:g}" for v in DEFAULT_SURVEY_OFFSET)
    synth.add_argument(
        "--survey-offset",
        dest="config:synth.survey_offset",
        nargs="?",
        const=DEFAULT_SURVEY_OFFSET,
        type=_offset,
        metavar="X,Y,Z",
        help=f"add a survey offset (default {default}) [synth.survey_offset]",
    )
    synth.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    synth.set_defaults(func=_cmd_synth)
    info = sub.add_parser("info", help="summarise point-cloud and model files",
                          description="Points, bounds, fields, median point spacing, the range of "
                          "colour and intensity, and the labels of each point-cloud file; of a "
                          "model file (.safetensors) its kind, features, per-scan rule, the "
                          "range each feature was trained on, its detection values.")  # fmt: skip
    info.add_argument("files", nargs="+", metavar="FILE", help="point-cloud or model files")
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


def _offset(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z, e.g. 512000,7010000,100")
    return values

"""The ``pointcrack3d`` command line: ``main(argv=None) -> int``.

Exit codes: 0 success, 1 bad input (a :class:`PointCrackError`, printed as one line), 2 usage.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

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
    from pathlib import Path

    from pointcrack3d.config import SynthConfig, save_config
    from pointcrack3d.io import write_cloud
    from pointcrack3d.io.atomic import atomic_path
    from pointcrack3d.synthetic import DEFAULT_SURVEY_OFFSET, scene_from_config, write_crack_truth

    out = Path(args.output)
    stem = out.with_suffix("")
    tables = [Path(f"{stem}.truth.cracks.csv"), Path(f"{stem}.truth.cracks.json")]
    resolved = Path(f"{stem}.synth.yaml")
    for path in [out, *tables, resolved]:
        with atomic_path(path, overwrite=args.overwrite):
            pass  # fail before simulating if any output exists
    offset = () if args.survey_offset is None else args.survey_offset or DEFAULT_SURVEY_OFFSET
    config = SynthConfig(preset=args.preset, seed=args.seed, kind=args.kind, n_scans=args.scans,
                         n_cracks=args.cracks, survey_offset=tuple(offset))  # fmt: skip
    scene = scene_from_config(config)
    write_cloud(scene.cloud, out, overwrite=True)
    write_crack_truth(scene, tables[0], tables[1], overwrite=True)
    save_config(config, resolved)
    n_crack = int((scene.cloud.labels > 0).sum())
    print(f"wrote {len(scene.cloud)} points ({n_crack} crack points, {len(scene.cracks)} cracks) "
          f"to {out}; crack table {tables[0]}")  # fmt: skip
    return 0


def _offset(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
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
    return parser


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


if __name__ == "__main__":
    sys.exit(main())

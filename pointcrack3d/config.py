"""One frozen dataclass per stage; one YAML file can set any of them.

The YAML file has one mapping per stage, keyed by the names in :class:`Config`; unknown keys
are an error naming the key. The CLI overrides single values with ``--set stage.key=value``.
``configs/default.yaml`` is generated from these classes: ``python -m pointcrack3d.config``.

The defaults are the recipe for training on a user's own scans on a CPU (chosen by
leave-one-scan-out cross-validation on real labelled scans, docs/experiments.md): a
quarter-width network on 1024-point tiles with the ``local`` shape descriptors, colour and
intensity scaled per scan, 10 epochs. ``configs/paper.yaml`` sets the paper's values instead.

:class:`DetectionParams` holds the values that turn probabilities into crack instances; it is
validated once, when it is made, and travels in the model file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import numpy as np
import yaml

from pointcrack3d.errors import ConfigError


@dataclass(frozen=True)
class TileConfig:
    """Voxel tiling and down-sampling (paper §III-A, Algorithm 1).

    Attributes:
        size: Cube side d in metres.
        n_points: Points per tile n.
        stride: Step s between cube origins in metres (s = d: no overlap).
        sampling: "voxel" (Algorithm 1) or "random" (the ablation).
        min_points: Cubes with fewer occupied points are skipped when training (detection
            pads every non-empty cube instead).
        descriptor_spacing: The "local" shape descriptors of a scan denser than this (metres)
            are computed among its points thinned to one per cube of this side, so that they
            see the same scale on any scanner (not in the paper; None = among all points,
            :class:`pointcrack3d.descriptors.LocalShape`). A model keeps the value it was
            trained with.
    """

    size: float = 0.5
    n_points: int = 1024
    stride: float = 0.5
    sampling: str = "voxel"
    min_points: int = 256
    descriptor_spacing: float | None = None


@dataclass(frozen=True)
class ModelConfig:
    """PointConv segmentation network (paper §III-B, Fig. 2).

    Attributes:
        features: Input features beside xyz: any of "intensity", "rgb" (Table III), "local"
            (full-resolution shape descriptors, :mod:`pointcrack3d.descriptors`) and
            "rgb_contrast" / "intensity_contrast" (each channel less its mean over the 16 and
            64 nearest points, :class:`~pointcrack3d.features.CloudFeatures`).
        width: Channel multiplier; 1.0 is the paper's network, smaller trains faster on a CPU.
        n_centroids: Points kept at each encoder level (the first equals the tile size).
        k_encoder: Neighbours per PointConv in the encoder.
        k_decoder: Neighbours per PointConv in the decoder (PointDeconv).
        radii: Density-estimation radius per level, in normalised tile units.
        dropout: Dropout before the last layer.
        scan_scaling: How each scan's colour and intensity are put on one scale before the
            min-max scaling fitted in training: "robust" (the scan's median and median
            absolute deviation, so any units; :func:`~pointcrack3d.features.robust_scale`) or
            "none" (raw values, as models made before this option).
    """

    features: tuple[str, ...] = (
        "rgb",
        "intensity",
        "local",
        "rgb_contrast",
        "intensity_contrast",
    )
    width: float = 0.25
    n_centroids: tuple[int, ...] = (1024, 256, 64, 16)
    k_encoder: int = 32
    k_decoder: int = 16
    radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.8)
    dropout: float = 0.5
    scan_scaling: str = "robust"

    def __post_init__(self) -> None:
        _check_stage(self, "model")


@dataclass(frozen=True)
class TrainConfig:
    """Training (paper §IV).

    Attributes:
        epochs: Passes over the training tiles.
        batch_size: Tiles per step.
        lr: Initial Adam learning rate.
        lr_step: Epochs between learning-rate halvings.
        lr_gamma: Factor applied every ``lr_step`` epochs.
        gamma: Focal-loss focusing parameter.
        alpha: Focal-loss weight of the positive class.
        loss: "focal" or "bce".
        augment_copies: Translated copies of each training cloud (U[0, 0.5] m shifts).
        jitter_sigma: Per-point jitter standard deviation in metres.
        jitter_clip: Per-point jitter clip in metres.
        edge_distance: Surface kept within this distance of a crack (crack-centred set).
        negatives: Share of the remaining surface blocks added as hard negatives (0 = paper).
        val_fraction: Share of cracks held out for validation.
        crack_balance: Exponent β of the per-crack loss weight (not in the paper): a point of
            a crack of n labelled points weighs (n_median / n)^β, clipped to [1,
            :data:`MAX_CRACK_WEIGHT`], n_median being the median crack size of the training
            scans, so thin, short cracks count for more than their few points; surface points
            weigh 1. 0 = every point alike (the paper).
        point_f1_slack: The detection values are chosen (``calibrate``, and after training on
            the validation scans) among those whose point F1 is at least the best
            single-threshold point F1 less this (not in the paper).
        seed: Seed of every random choice in training.
        device: "cpu", "cuda" or "auto".
        threads: Torch threads (0 = leave torch's default).
    """

    epochs: int = 10
    batch_size: int = 5
    lr: float = 0.01
    lr_step: int = 5
    lr_gamma: float = 0.5
    gamma: float = 4.0
    alpha: float = 0.75
    loss: str = "focal"
    augment_copies: int = 4
    jitter_sigma: float = 0.001
    jitter_clip: float = 0.005
    edge_distance: float = 0.15
    negatives: float = 1.0
    val_fraction: float = 1 / 3
    crack_balance: float = 0.5
    point_f1_slack: float = 0.05
    seed: int = 0
    device: str = "auto"
    threads: int = 0

    def __post_init__(self) -> None:
        _check_stage(self, "train")


#: Largest loss weight ``train.crack_balance`` gives a crack point.
MAX_CRACK_WEIGHT = 10.0


def _number(value: Any, name: str, *, integer: bool = False) -> float:
    """``value`` as a finite int / float, or ConfigError naming ``name``."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if ok and integer and not float(value).is_integer():
        ok = False
    if not ok or not np.isfinite(value):
        kind = "a whole number" if integer else "a number"
        raise ConfigError(f"detection {name}: expected {kind}, got {value!r}")
    return value


#: Valid values of the stage settings, by (stage, key): a test of the value and the rule said
#: when it fails. None passes wherever a key may be None.
_RULES: dict[tuple[str, str], tuple[Any, str]] = {
    ("train", "epochs"): (lambda v: v >= 1, ">= 1"),
    ("train", "batch_size"): (lambda v: v >= 1, ">= 1"),
    ("model", "scan_scaling"): (lambda v: v in ("none", "robust"), "none or robust"),
    ("train", "lr"): (lambda v: v >= 0, ">= 0 (0: the weights stay)"),
    ("train", "lr_step"): (lambda v: v >= 1, ">= 1"),
    ("train", "lr_gamma"): (lambda v: 0 < v <= 1, "in (0, 1]"),
    ("train", "gamma"): (lambda v: v >= 0, ">= 0"),
    ("train", "alpha"): (lambda v: 0 <= v <= 1, "in [0, 1]"),
    ("train", "loss"): (lambda v: v in ("focal", "bce"), "focal or bce"),
    ("train", "augment_copies"): (lambda v: v >= 0, ">= 0"),
    ("train", "jitter_sigma"): (lambda v: v >= 0, ">= 0 metres"),
    ("train", "jitter_clip"): (lambda v: v >= 0, ">= 0 metres"),
    ("train", "edge_distance"): (lambda v: v > 0, "> 0 metres"),
    ("train", "negatives"): (lambda v: 0 <= v <= 1, "in [0, 1]"),
    ("train", "val_fraction"): (lambda v: 0 <= v < 1, "in [0, 1) (0: no validation)"),
    ("train", "crack_balance"): (lambda v: v >= 0, ">= 0"),
    ("train", "point_f1_slack"): (lambda v: 0 <= v <= 1, "in [0, 1]"),
    ("train", "seed"): (lambda v: v >= 0, ">= 0"),
    ("train", "device"): (lambda v: v in ("cpu", "cuda", "auto"), "cpu, cuda or auto"),
    ("train", "threads"): (lambda v: v >= 0, ">= 0 (0 = torch's default)"),
    ("detect", "descriptor_spacing"): (lambda v: v >= 0, ">= 0 metres (0 = every point)"),
    ("detect", "batch_size"): (lambda v: v >= 1, ">= 1"),
    ("detect", "device"): (lambda v: v in ("cpu", "cuda", "auto"), "cpu, cuda or auto"),
    ("synth", "seed"): (lambda v: v >= 0, ">= 0"),  # the recipe checks the others
    ("synth", "panels"): (lambda v: v >= 1, ">= 1"),
}


def _check_stage(config: Any, stage: str) -> None:
    """Refuse, naming the key, the first value of ``config`` outside its :data:`_RULES`."""
    for f in fields(config):
        rule = _RULES.get((stage, f.name))
        value = getattr(config, f.name)
        if rule is None or value is None:
            continue
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if number and not np.isfinite(value) or not rule[0](value):
            raise ConfigError(f"{stage}.{f.name} must be {rule[1]}, got {value!r}")


@dataclass(frozen=True)
class DetectionParams:
    """Every value that turns per-point crack probabilities into crack instances.

    The paper's Table V gives Δ_H, Δ_r and Δ_n (the defaults); the rest are additions, each
    off at 0. Values are checked when the object is made: a bad one raises ConfigError naming
    it. A model file carries the values chosen for it (``calibrate``).

    Attributes:
        threshold: Δ_H in (0, 1): a point with ``prob >= threshold`` is a crack point.
        radius: Δ_r in metres, > 0: crack points at most this far apart are one crack.
        min_points: Δ_n, >= 1: cracks with fewer points are dropped.
        min_mean_prob: Δ_p in [0, 1]: cracks whose points' mean probability is below it are
            dropped; 0 = off.
        seed_threshold: Δ_S in (Δ_H, 1]: only points at or above it are linked into cracks,
            the other crack points join the nearest (seeded growth); 0 = off.
        split_angle: Degrees in (0, 90): cracks are split where traces cross or meet at more
            than this angle (trace splitting); 0 = off.
        join_gap: Metres, >= 0: pieces of a crack whose ends face each other across a gap at
            most this wide are joined (gap joining); 0 = off.
        join_angle: Degrees in (0, 90): the most that each end's direction may differ from the
            step across the gap for the pieces to be joined.
        stride: Tile stride in metres at detection; None = the model's tile size.
        n_points: Points per tile at detection; None = the model's training tiles'.
    """

    threshold: float = 0.59
    radius: float = 0.04
    min_points: int = 20
    min_mean_prob: float = 0.0
    seed_threshold: float = 0.0
    split_angle: float = 0.0
    join_gap: float = 0.0
    join_angle: float = 30.0
    stride: float | None = None
    n_points: int | None = None

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, rule: str) -> None:
            if not ok:
                raise ConfigError(f"detection {name} must be {rule}, got {getattr(self, name)!r}")

        h = _number(self.threshold, "threshold")
        check("threshold", 0 < h < 1, "in (0, 1)")
        check("radius", _number(self.radius, "radius") > 0, "> 0 metres")
        check("min_points", _number(self.min_points, "min_points", integer=True) >= 1, ">= 1")
        check("min_mean_prob", 0 <= _number(self.min_mean_prob, "min_mean_prob") <= 1,
              "in [0, 1] (0 = off)")  # fmt: skip
        seed = _number(self.seed_threshold, "seed_threshold")
        check("seed_threshold", seed == 0 or h < seed <= 1,
              f"0 (off) or in (threshold {h:g}, 1]")  # fmt: skip
        angle = _number(self.split_angle, "split_angle")
        check("split_angle", angle == 0 or 0 < angle < 90, "0 (off) or in (0, 90) degrees")
        check("join_gap", _number(self.join_gap, "join_gap") >= 0, ">= 0 metres (0 = off)")
        check("join_angle", 0 < _number(self.join_angle, "join_angle") < 90, "in (0, 90) degrees")
        if self.stride is not None:
            check("stride", _number(self.stride, "stride") > 0, "> 0 metres or None")
        if self.n_points is not None:
            check("n_points", 1 <= _number(self.n_points, "n_points", integer=True) <= 65536,
                  "in 1..65536 or None")  # fmt: skip
        for name, kind in (("min_points", int), ("n_points", int)):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, kind(value))
        floats = ("threshold", "radius", "min_mean_prob", "seed_threshold", "split_angle",
                  "join_gap", "join_angle")  # fmt: skip
        for name in floats:
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.stride is not None:
            object.__setattr__(self, "stride", float(self.stride))

    @property
    def seeded(self) -> bool:
        """Whether seeded growth is on (Δ_S > 0)."""
        return self.seed_threshold > 0


def detection_from_dict(data: Any, where: str) -> DetectionParams:
    """:class:`DetectionParams` from a mapping as :func:`config_to_dict` writes it, types
    checked strictly (no strings for numbers): for values read from a file."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: detection values must be a mapping, got {data!r}")
    known = {f.name for f in fields(DetectionParams)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown detection value(s) {unknown}")
    try:
        return DetectionParams(**data)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class DetectConfig:
    """Detection: merge, threshold and cluster (paper §III-C).

    Each of the fields named as :class:`DetectionParams`' overrides the model's value of it
    where given; None = the model's own (chosen on labelled scans by ``calibrate``; the
    paper's Table V for a model without them). See :class:`DetectionParams` for each value.

    Attributes:
        threshold: Δ_H, crack probability threshold in (0, 1) (default: the model's).
        radius: Δ_r, clustering distance in metres (default: the model's).
        min_points: Δ_n, smallest crack in points (default: the model's).
        min_mean_prob: Δ_p, smallest mean crack probability of a crack, 0 = off (default: the
            model's).
        seed_threshold: Δ_S, seeded growth threshold, 0 = off (default: the model's).
        split_angle: Trace splitting angle in degrees, 0 = off (default: the model's).
        join_gap: Widest gap in metres that gap joining bridges, 0 = off (default: the model's).
        join_angle: Gap joining's largest angle in degrees (default: the model's).
        stride: Tile stride in metres (default: the model's, else its tile size).
        n_points: Points per tile seen by the network; more show it finer cracks, for more
            network time (default: the model's).
        descriptor_spacing: Spacing in metres the "local" shape descriptors are computed at,
            for a scan much denser than the model's training scans; 0 = among every point
            (default: the model's). A model calibrated with it carries it.
        batch_size: Tiles per network call (default: 8 on the CPU, 64 on a CUDA device,
            whose throughput grows with the batch).
        device: cpu, cuda or auto.
    """

    threshold: float | None = None
    radius: float | None = None
    min_points: int | None = None
    min_mean_prob: float | None = None
    seed_threshold: float | None = None
    split_angle: float | None = None
    join_gap: float | None = None
    join_angle: float | None = None
    stride: float | None = None
    n_points: int | None = None
    descriptor_spacing: float | None = None
    batch_size: int | None = None
    device: str = "auto"

    def __post_init__(self) -> None:
        _check_stage(self, "detect")

    def overrides(self) -> dict[str, Any]:
        """The detection values this configuration sets (those not None)."""
        names = [f.name for f in fields(DetectionParams)]
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    def resolve(self, params: DetectionParams | None) -> DetectionParams:
        """``params`` (a model's values; None = the paper's) with this configuration's
        overrides, checked."""
        return replace(params or DetectionParams(), **self.overrides())


@dataclass(frozen=True)
class SynthConfig:
    """Simulated scans (see :mod:`pointcrack3d.synthetic`).

    Attributes:
        preset: "tiny", "train" or "benchmark".
        seed: Seed of every random choice.
        kind: "cliff" or "tunnel" (None = the preset's, a cliff).
        size: Cliff (width, height) or tunnel (width, height, length) in metres (empty = preset).
        n_cracks: Cracks carved (None = preset); cracks no scan sees are dropped.
        spacing: Point spacing at the nominal range in metres (None = preset).
        n_scans: Scanner poses merged into one cloud (None = 1).
        survey_offset: (x, y, z) added to every coordinate (empty = none).
        orientation: (yaw_deg, tilt_deg) of the rock (empty = drawn from the seed).
        width_range: (min, max) crack opening in metres (empty = preset, 0.005..0.35).
        material: "rock", "concrete" or "masonry" (None = rock).
        intensity_units: "unit" (0..1), "counts", "las", "db" or "random" (None = unit).
        n_veins: Mineral veins (colour only) per 6 m² of surface (None = 0).
        range_noise: Standard deviation of the range noise in metres (None = 2 mm on rock,
            1 mm on concrete and masonry).
        panels: Scenes of this preset set side by side, seeds ``seed`` on, written a panel at
            a time (:mod:`pointcrack3d.synth.panels`: a large scan without a whole-scan array
            in memory).
    """

    preset: str = "tiny"
    seed: int = 0
    kind: str | None = None
    size: tuple[float, ...] = ()
    n_cracks: int | None = None
    spacing: float | None = None
    n_scans: int | None = None
    survey_offset: tuple[float, ...] = ()
    orientation: tuple[float, ...] = ()
    width_range: tuple[float, ...] = ()
    material: str | None = None
    intensity_units: str | None = None
    n_veins: int | None = None
    range_noise: float | None = None
    panels: int = 1

    def __post_init__(self) -> None:
        _check_stage(self, "synth")


@dataclass(frozen=True)
class Config:
    """Every stage's configuration, as one YAML file holds it."""

    tile: TileConfig = field(default_factory=TileConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Turn a YAML or CLI value into the annotated type, or raise ConfigError naming ``where``."""
    origin = get_origin(hint)
    if origin is tuple:
        (item,) = {a for a in get_args(hint) if a is not Ellipsis}
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(v, item, where) for v in value)
    args = [a for a in get_args(hint) if a is not type(None)]
    if args and len(get_args(hint)) > len(args):  # Optional[...]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _coerce(value, args[0], where)
    try:
        if hint is bool:
            if isinstance(value, str):
                if value.lower() in ("true", "yes", "1"):
                    return True
                if value.lower() in ("false", "no", "0"):
                    return False
                raise ValueError(value)
            return bool(value)
        if hint is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if hint is float:
            return float(value)
        if hint is str:
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: cannot read {value!r} as {hint.__name__}") from None
    return value


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints = get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    values = {}
    for name, value in data.items():
        hint = hints[name]
        if is_dataclass(hint):
            values[name] = _build(hint, value, f"{where}.{name}")
        else:
            values[name] = _coerce(value, hint, f"{where}.{name}")
    return cls(**values)


def config_from_dict(data: dict[str, Any], where: str = "config") -> Config:
    """Build a :class:`Config` from nested mappings; missing keys keep their defaults."""
    return _build(Config, data or {}, where)


def load_config(path: str | Path | None) -> Config:
    """Read a YAML configuration file (None gives the defaults)."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    return config_from_dict(data, str(path))


def apply_overrides(config: Config, overrides: list[str]) -> Config:
    """Apply ``stage.key=value`` strings, as given to the CLI's ``--set``."""
    for item in overrides:
        key, sep, value = item.partition("=")
        stage, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set {item!r}: expected stage.key=value, e.g. detect.radius=0.05")
        if not hasattr(config, stage):
            raise ConfigError(f"--set {item!r}: unknown stage '{stage}'")
        section = getattr(config, stage)
        parsed = yaml.safe_load(value) if value.strip() else value
        merged = {**config_to_dict(section), name: parsed}
        config = replace(config, **{stage: _build(type(section), merged, f"--set {stage}")})
    return config


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (tuples as lists), ready for YAML or JSON."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return {k: plain(v) for k, v in dataclasses.asdict(config).items()}


def save_config(config: Any, path: str | Path) -> None:
    """Write a resolved configuration as YAML (atomically)."""
    from pointcrack3d.io.atomic import atomic_path

    with atomic_path(path, overwrite=True) as tmp:
        Path(tmp).write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))


def default_yaml() -> str:
    """``configs/default.yaml``: every key of every stage with its default."""
    head = (
        "# PointCrack3D configuration: one mapping per stage; every key is optional and defaults\n"
        "# to the value shown. Use with --config FILE; override single values with\n"
        "# --set stage.key=value. Generated from pointcrack3d/config.py by\n"
        "# `python scripts/default_config.py`: do not edit by hand.\n"
    )
    return head + yaml.safe_dump(config_to_dict(Config()), sort_keys=False)

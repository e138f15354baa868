"""The self-describing model file.

One safetensors file: the network weights as tensors, and in the safetensors header metadata a
JSON document under the key ``pointcrack3d`` holding the format version, the architecture
hyper-parameters, the feature list, the feature normalisation statistics, the tiling parameters,
the detection values (:class:`~pointcrack3d.config.DetectionParams`, a typed block read back
into that type) and the training metadata. Loading reads tensors and JSON only: nothing in the
file is executed. Version 1 files, which kept the detection values among the metadata, are read
too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pointcrack3d.config import DetectionParams, TileConfig, config_to_dict, detection_from_dict
from pointcrack3d.errors import ConfigError, ModelFileError

FORMAT = "pointcrack3d-model"
FORMAT_VERSION = 2
#: Versions this release reads.
READ_VERSIONS = (1, 2)
#: The detection values a version 1 file kept among its metadata.
_V1_DETECTION = ("threshold", "radius", "min_points", "min_mean_prob", "seed_threshold",
                 "split_angle", "stride", "n_points")  # fmt: skip
_KEY = "pointcrack3d"


@dataclass
class ModelBundle:
    """A network with everything needed to run it on a new scan.

    Attributes:
        model: The network, in eval mode.
        features: Input features beside xyz, in channel order (e.g. ("rgb", "intensity")).
        normalizer: JSON-able statistics of :class:`~pointcrack3d.features.FeatureNormalizer`.
        tile: The tiling the network was trained with.
        meta: Training metadata (data, epochs, metrics, calibration scores, versions).
        detection: The detection values chosen for the network (``calibrate``); None = none
            chosen (detection then uses the paper's).
    """

    model: torch.nn.Module
    features: tuple[str, ...]
    normalizer: dict[str, Any]
    tile: TileConfig
    meta: dict[str, Any] = field(default_factory=dict)
    detection: DetectionParams | None = None


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A module's state as contiguous CPU tensors."""
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def save_model(bundle: ModelBundle, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``bundle`` as one safetensors file (atomically)."""
    from safetensors.torch import save_file

    from pointcrack3d.io.atomic import atomic_path

    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "hparams": bundle.model.hparams,
        "features": list(bundle.features),
        "normalizer": bundle.normalizer,
        "tile": config_to_dict(bundle.tile),
        "detection": None if bundle.detection is None else config_to_dict(bundle.detection),
        "meta": bundle.meta,
    }
    tensors = _tensors(bundle.model)
    path = Path(path)
    with atomic_path(path, overwrite=overwrite) as tmp:
        save_file(tensors, str(tmp), metadata={_KEY: json.dumps(header)})
    return path


def read_header(path: str | Path) -> dict[str, Any]:
    """The JSON header of a model file (or shipped model's name), checked for format and
    version."""
    from safetensors import safe_open

    path = model_path(path)
    if not path.is_file():
        raise ModelFileError(path, "no such model file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except Exception as exc:  # safetensors raises several types for corrupt files
        raise ModelFileError(path, f"not a safetensors model file ({exc})") from None
    if _KEY not in metadata:
        raise ModelFileError(path, "a safetensors file, but not a PointCrack3D model")
    try:
        header = json.loads(metadata[_KEY])
    except json.JSONDecodeError as exc:
        raise ModelFileError(path, f"corrupt model header: {exc}") from None
    if header.get("format") != FORMAT:
        raise ModelFileError(path, f"unknown model format {header.get('format')!r}")
    if header.get("version") not in READ_VERSIONS:
        raise ModelFileError(
            path,
            f"model format version {header.get('version')}, this release reads "
            f"versions {', '.join(map(str, READ_VERSIONS))}: retrain or upgrade pointcrack3d",
        )
    return header


def load_model(path: str | Path | None = None, device: str | torch.device = "cpu") -> ModelBundle:
    """Read a model file written by :func:`save_model` (None: the shipped default model; a name
    of :data:`BUILTIN_MODELS`: that shipped model); the network is in eval mode."""
    from safetensors.torch import load_file

    from pointcrack3d.features import FEATURE_COLUMNS

    path = model_path(path)
    header = read_header(path)
    try:
        model = _network_class(header["hparams"]).from_hparams(header["hparams"])
        state = load_file(str(path), device="cpu")
        model.load_state_dict(state, strict=True)
        tile = TileConfig(**header["tile"])
        detection = _detection(header)
        unknown = [name for name in header["features"] if name not in FEATURE_COLUMNS]
        if unknown:
            raise ValueError(f"unknown input features {unknown}")
    except ModelFileError:
        raise
    except ConfigError as exc:
        raise ModelFileError(path, str(exc)) from None
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(path, f"model file does not match this release: {exc}") from None
    model.to(device).eval()
    return ModelBundle(
        model=model,
        features=tuple(header["features"]),
        normalizer=header["normalizer"],
        tile=tile,
        detection=detection,
        meta=header.get("meta", {}),
    )


def _network_class(hparams: dict[str, Any]):
    """The class a model file's weights are for: the network, or a baseline's trees."""
    from pointcrack3d.model import PointConvSegNet

    kind = hparams.get("kind") if isinstance(hparams, dict) else None
    if kind in ("gbm", "mpfh"):
        from pointcrack3d.baselines import PointMLP, TreeEnsemble

        return TreeEnsemble if kind == "gbm" else PointMLP
    return PointConvSegNet


def _detection(header: dict[str, Any]) -> DetectionParams | None:
    """The detection values of a model header: its typed block, or a version 1 file's flat
    metadata (a seed threshold at or below Δ_H there meant off)."""
    if header["version"] >= 2:
        block = header.get("detection")
        return None if block is None else detection_from_dict(block, "detection")
    meta = header.get("meta", {})
    if "threshold" not in meta:
        return None
    old = {k: meta[k] for k in _V1_DETECTION if meta.get(k) is not None}
    if old.get("seed_threshold", 0) <= old["threshold"]:
        old["seed_threshold"] = 0.0
    return detection_from_dict(old, "detection")


#: Models shipped inside the package, by the name ``--model`` takes: the default (simulated
#: rock, concrete and masonry; colour and intensity scaled per scan) and the earlier one trained
#: on simulated rock alone (``docs/model-card.md`` scores both).
BUILTIN_MODELS = {"default": "default_model.safetensors", "rock": "rock_model.safetensors"}
#: Where the shipped models are.
_DATA = Path(__file__).parent.parent / "data"


def default_model_path() -> Path:
    """The model shipped inside the package, used when no ``--model`` is given."""
    return _DATA / BUILTIN_MODELS["default"]


def model_path(path: str | Path | None) -> Path:
    """The file of ``path``: None is the default model, and a name of :data:`BUILTIN_MODELS`
    with no file of that name the shipped model of that name."""
    if path is None:
        return default_model_path()
    if str(path) in BUILTIN_MODELS and not Path(path).exists():
        return _DATA / BUILTIN_MODELS[str(path)]
    return Path(path)

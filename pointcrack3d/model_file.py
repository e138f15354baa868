"""The self-describing model file (DESIGN.md, "Model file").

One safetensors file: the network weights as tensors, and in the safetensors header metadata a
JSON document under the key ``pointcrack3d`` holding the format version, the architecture
hyper-parameters, the feature list, the feature normalisation statistics, the tiling parameters
and the training metadata. Loading reads tensors and JSON only: nothing in the file is executed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from pointcrack3d.config import TileConfig, config_to_dict
from pointcrack3d.errors import ModelFileError
from pointcrack3d.refine import PointRefiner, refiner_from_state, refiner_state

FORMAT = "pointcrack3d-model"
FORMAT_VERSION = 1
_KEY = "pointcrack3d"
#: Prefix of an ensemble member's tensors: ``member0.``, ``member1.``, ...
_MEMBER = "member"


@dataclass
class ModelBundle:
    """A network with everything needed to run it on a new scan.

    Attributes:
        model: The network, in eval mode.
        features: Input features beside xyz, in channel order (e.g. ("rgb", "intensity")).
        normalizer: JSON-able statistics of :class:`~pointcrack3d.tiling.FeatureNormalizer`.
        tile: The tiling the network was trained with.
        meta: Training metadata (data, epochs, metrics, command, versions).
        refiner: The point refiner fitted when the model was calibrated, or None
            (:mod:`pointcrack3d.refine`).
        members: Further networks taking the same input (features, normalisation, tiling),
            whose probabilities detection averages with ``model``'s (an ensemble, made by
            :func:`ensemble_models`); none for a single network.
    """

    model: torch.nn.Module
    features: tuple[str, ...]
    normalizer: dict[str, Any]
    tile: TileConfig
    meta: dict[str, Any] = field(default_factory=dict)
    refiner: PointRefiner | None = None
    members: tuple[torch.nn.Module, ...] = ()

    @property
    def networks(self) -> tuple[torch.nn.Module, ...]:
        """``model`` and its ``members``: the networks whose probabilities are averaged."""
        return (self.model, *self.members)


def _tensors(module: torch.nn.Module, prefix: str = "") -> dict[str, torch.Tensor]:
    """A module's state as contiguous CPU tensors, its keys under ``prefix``."""
    return {prefix + k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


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
        "meta": bundle.meta,
        "refiner": None if bundle.refiner is None else bundle.refiner.hparams,
        "members": [m.hparams for m in bundle.members],
    }
    tensors = _tensors(bundle.model)
    for i, member in enumerate(bundle.members):
        tensors.update(_tensors(member, f"{_MEMBER}{i}."))
    tensors.update(refiner_state(bundle.refiner))
    path = Path(path)
    with atomic_path(path, overwrite=overwrite) as tmp:
        save_file(tensors, str(tmp), metadata={_KEY: json.dumps(header)})
    return path


def read_header(path: str | Path) -> dict[str, Any]:
    """The JSON header of a model file, checked for format and version."""
    from safetensors import safe_open

    path = Path(path)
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
    if header.get("version") != FORMAT_VERSION:
        raise ModelFileError(
            path,
            f"model format version {header.get('version')}, this release reads "
            f"{FORMAT_VERSION}: retrain or upgrade pointcrack3d",
        )
    return header


def load_model(path: str | Path, device: str | torch.device = "cpu") -> ModelBundle:
    """Read a model file written by :func:`save_model`; the network is in eval mode."""
    from safetensors.torch import load_file

    from pointcrack3d.model import PointConvSegNet
    from pointcrack3d.tiling import FEATURE_COLUMNS

    header = read_header(path)
    try:
        model = PointConvSegNet.from_hparams(header["hparams"])
        state = load_file(str(path), device="cpu")
        refiner = refiner_from_state(header.get("refiner"), state, path)
        members = []
        for i, hparams in enumerate(header.get("members", [])):
            prefix = f"{_MEMBER}{i}."
            own = {k[len(prefix) :]: state.pop(k) for k in list(state) if k.startswith(prefix)}
            member = PointConvSegNet.from_hparams(hparams)
            member.load_state_dict(own, strict=True)
            members.append(member.to(device).eval())
        model.load_state_dict(state, strict=True)
        tile = TileConfig(**header["tile"])
        n_columns = sum(FEATURE_COLUMNS[name] for name in header["features"])
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(path, f"model file does not match this release: {exc}") from None
    if refiner is not None and refiner.hparams["n_inputs"] != 3 + 2 * n_columns:
        raise ModelFileError(
            path,
            f"its point refiner takes {refiner.hparams['n_inputs']} inputs, but the model's "
            f"features give {3 + 2 * n_columns}",
        )
    model.to(device).eval()
    return ModelBundle(
        model=model,
        features=tuple(header["features"]),
        normalizer=header["normalizer"],
        tile=tile,
        meta=header.get("meta", {}),
        refiner=refiner,
        members=tuple(members),
    )


def default_model_path() -> Path:
    """The model shipped inside the package, used when no ``--model`` is given."""
    return Path(__file__).parent / "data" / "default_model.safetensors"


def ensemble_models(paths: list[str | Path]) -> ModelBundle:
    """One model averaging the networks of the model files at ``paths`` (not in the paper).

    The networks must take the same input: the same features, feature normalisation and
    tiling (e.g. networks fine-tuned from one model with ``train --init``, which keeps them).
    The first file gives the metadata, detection values and point refiner, which were chosen
    for its network alone: calibrate the ensemble (``pointcrack3d calibrate``) before use.
    Members of ensembles given are members again.

    Raises:
        ModelFileError: Fewer than two networks, or a file whose input differs from the
            first's (naming it and what differs).
    """
    if not paths:
        raise ModelFileError(None, "an ensemble needs model files")
    bundles = [load_model(p) for p in paths]
    first = bundles[0]
    for path, other in zip(paths[1:], bundles[1:], strict=True):
        for what, a, b in (
            ("features", tuple(first.features), tuple(other.features)),
            ("feature normalisation", first.normalizer, other.normalizer),
            ("tiling", first.tile, other.tile),
        ):
            if a != b:
                raise ModelFileError(
                    path, f"its {what} differ from {Path(paths[0]).name}'s: it cannot join them"
                )
    networks = [n for b in bundles for n in b.networks]
    if len(networks) < 2:
        raise ModelFileError(paths[0], "an ensemble needs two or more networks")
    meta = {**first.meta, "ensemble_of": [str(p) for p in paths]}
    return replace(first, meta=meta, members=tuple(networks[1:]))

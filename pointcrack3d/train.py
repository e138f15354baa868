"""Training on labelled scans (paper §IV): focal loss, Adam, step decay, checkpoints, resume.

The run folder holds ``model.safetensors`` (the epoch with the best validation F1 at its own
threshold, with the detection values of :func:`pointcrack3d.calibrate.calibrate_detection`
chosen on the validation parts of the scans when training completes), ``last.safetensors``,
``last.ckpt`` (everything ``--resume`` needs), ``log.csv``, TensorBoard events under ``tb/``
and the resolved ``config.yaml``. Every random choice of epoch ``e`` is drawn from generators
seeded with ``(seed, e)``, so a resumed run continues exactly as an uninterrupted one would.
The data (splits, crack-centred sets, tiles) come from :mod:`pointcrack3d.dataset`.
"""

from __future__ import annotations

import csv
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config, DetectionParams, config_to_dict, save_config
from pointcrack3d.dataset import TileSet, prepare_data
from pointcrack3d.errors import BadInputError, PointCrackError
from pointcrack3d.metrics import best_threshold
from pointcrack3d.model.file import ModelBundle, save_model

LOG_COLUMNS = (
    "epoch",
    "lr",
    "train_loss",
    "val_loss",
    "val_precision",
    "val_recall",
    "val_f1",
    "val_threshold",
    "val_best_f1",
    "seconds",
)


def _loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    config: Config,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean loss over the points, each point's loss times its ``weight`` when given."""
    from pointcrack3d.losses import binary_cross_entropy, focal_loss

    tc = config.train
    reduction = "mean" if weight is None else "none"
    if tc.loss == "focal":
        loss = focal_loss(logits, target, gamma=tc.gamma, alpha=tc.alpha, reduction=reduction)
    elif tc.loss == "bce":
        loss = binary_cross_entropy(logits, target, reduction=reduction)
    else:
        raise PointCrackError(f"train.loss {tc.loss!r}: expected 'focal' or 'bce'")
    return loss if weight is None else (loss * weight).mean()


def _predict_tiles(model, tiles: TileSet, config: Config, device) -> tuple[np.ndarray, float]:
    """Sample probabilities (T, n) of the tiles and their mean loss."""
    model.eval()
    losses, probs = [], []
    bs = max(1, config.train.batch_size)
    with torch.inference_mode():
        for i in range(0, len(tiles), bs):
            x = torch.from_numpy(tiles.coords[i : i + bs]).to(device)
            f = None
            if tiles.feats.shape[2]:
                f = torch.from_numpy(tiles.feats[i : i + bs]).to(device)
            y = torch.from_numpy(tiles.labels[i : i + bs]).to(device)
            logits = model(x, f)
            losses.append(float(_loss(logits, y, config)) * x.shape[0])
            probs.append(torch.sigmoid(logits).float().cpu().numpy())
    return np.concatenate(probs), sum(losses) / len(tiles)


def _evaluate(model, tiles: TileSet, config: Config, device) -> dict[str, float]:
    from pointcrack3d.metrics import point_metrics

    if len(tiles) == 0:
        nan = math.nan
        return {"val_loss": nan, "precision": nan, "recall": nan, "f1": nan, "threshold": nan,
                "best_f1": nan}  # fmt: skip
    probs, loss = _predict_tiles(model, tiles, config, device)
    m = point_metrics(tiles.labels.reshape(-1) > 0, probs.reshape(-1) >= 0.5)
    threshold, best_f1 = best_threshold(tiles.labels, probs)
    return {
        "val_loss": loss,
        "precision": m["precision"],
        "recall": m["recall"],
        "f1": m["f1"],
        "threshold": threshold,
        "best_f1": best_f1,
    }


#: What a run writes into its folder before its first checkpoint.
RUN_FILES = ("config.yaml", "log.csv", "tb", "init.safetensors", "model.safetensors",
             "last.safetensors")  # fmt: skip


def _fresh_start(out: Path) -> bool:
    """Whether a new run may start in ``out``: it is empty, or holds only what a run killed
    before its first checkpoint leaves (:data:`RUN_FILES`, temporary files), which the new run
    replaces."""
    if (out / "last.ckpt").exists():
        return False
    return all(p.name in RUN_FILES or ".part" in p.name for p in out.iterdir())


def _open_run(out: Path, resume: bool, init, config: Config):
    """Check the run folder, copy the model to fine-tune into it; the model to start from
    (or None) and the configuration (with that model's tile and model sections)."""
    if resume and not (out / "last.ckpt").is_file():
        raise BadInputError(
            out / "last.ckpt",
            "nothing to resume: no checkpoint in the run folder (run it again "
            "without --resume to start over)",
        )
    if not resume and out.exists() and not _fresh_start(out):
        raise BadInputError(out, "run folder is not empty; use --resume or a new folder")
    out.mkdir(parents=True, exist_ok=True)
    init_path = out / "init.safetensors"
    if init is not None and not resume:
        load_init(init, config)  # a readable model file, before anything is copied
        shutil.copyfile(init, init_path)
    if init_path.is_file():
        return load_init(init_path, config)
    return None, config


def _train_epoch(model, optim, tiles: TileSet, config: Config, rng, device, bar) -> float:
    """One pass over the tiles in the order of ``rng``, jittered; the mean training loss."""
    tc = config.train
    from pointcrack3d.dataset import jitter

    clip, sigma = tc.jitter_clip / config.tile.size, tc.jitter_sigma / config.tile.size
    bs = max(1, tc.batch_size)
    model.train()
    order = rng.permutation(len(tiles))
    total, seen = 0.0, 0
    for i in bar(range(0, len(order), bs)):
        idx = np.sort(order[i : i + bs])
        if idx.size < 2 and len(order) > 1:  # batch norm needs two tiles
            continue
        coords = jitter(tiles.coords[idx], rng, sigma=sigma, clip=clip)
        x = torch.from_numpy(coords.astype(np.float32)).to(device)
        f = torch.from_numpy(tiles.feats[idx]).to(device) if tiles.feats.shape[2] else None
        y = torch.from_numpy(tiles.labels[idx]).to(device)
        w = None if tiles.weights is None else torch.from_numpy(tiles.weights[idx]).to(device)
        loss = _loss(model(x, f), y, config, w)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        total += float(loss.detach()) * idx.size
        seen += idx.size
    return total / max(seen, 1)


def _log_row(log_path: Path, writer, row: dict) -> None:
    with open(log_path, "a", newline="") as fh:
        csv.writer(fh).writerow([row[c] for c in LOG_COLUMNS])
    if writer is not None:
        for key in LOG_COLUMNS[1:]:
            writer.add_scalar(key, row[key], row["epoch"])
        writer.flush()


def _kept_threshold(val: dict) -> DetectionParams | None:
    """Detection values of a network not yet calibrated: its validation threshold as Δ_H and
    the paper's other values (None where there was no validation tile)."""
    h = val["threshold"]
    return None if math.isnan(h) or not 0 < h < 1 else DetectionParams(threshold=h)


def _optimiser(model, config: Config, out: Path, resume: bool, device):
    """Adam with step decay, its state from the run's checkpoint when resuming (else the run's
    config.yaml and the log's header are written); the optimiser, the scheduler, the first
    epoch to run and the best validation F1 so far."""
    tc = config.train
    optim = torch.optim.Adam(model.parameters(), lr=tc.lr, betas=(0.9, 0.999), eps=1e-7)
    sched = torch.optim.lr_scheduler.StepLR(optim, step_size=tc.lr_step, gamma=tc.lr_gamma)
    if not resume:
        save_config(config, out / "config.yaml")
        with open(out / "log.csv", "w", newline="") as fh:
            csv.writer(fh).writerow(LOG_COLUMNS)
        return optim, sched, 0, -1.0
    ckpt = out / "last.ckpt"
    try:
        state = torch.load(ckpt, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        epoch, best = int(state["epoch"]), float(state["best_f1"])
    except Exception as exc:  # truncated, foreign or of another network: torch raises many kinds
        raise BadInputError(
            ckpt, f"not a checkpoint of this run: {str(exc).splitlines()[0]}"
        ) from None
    _truncate_log(out / "log.csv", epoch)
    return optim, sched, epoch, best


def _truncate_log(path: Path, epoch: int) -> None:
    """Keep the log's rows of the epochs up to the checkpoint's: a run killed after logging an
    epoch but before its checkpoint logs that epoch again on resume, once."""
    if not path.is_file():
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    kept = rows[:1] + [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= epoch]
    if kept != rows:
        from pointcrack3d.io.atomic import write_csv

        write_csv(path, kept[0] if kept else LOG_COLUMNS, kept[1:], overwrite=True)


def train_model(
    clouds: Sequence[PointCloud],
    config: Config,
    out_dir: str | Path,
    *,
    resume: bool = False,
    init: str | Path | None = None,
    progress: bool = False,
    stop_after: int | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> Path:
    """Train a network on labelled clouds; return the path of the best model file.

    Args:
        clouds: Labelled scans (``labels``; ``instance`` if known).
        config: The resolved configuration (tile, model and train sections are used).
        out_dir: Run folder; must be new or empty unless ``resume``.
        resume: Continue from ``out_dir/last.ckpt``.
        init: A model file to start from instead of random weights (fine-tuning, e.g. the
            shipped model on a user's own scans). The run takes that model's tiling,
            architecture, features and feature scaling in place of ``config``'s tile and
            model sections, and keeps a copy of it as ``out_dir/init.safetensors``, which
            ``resume`` starts from again.
        progress: Show progress bars.
        stop_after: Stop after this many epochs in this call (for tests of ``resume``).
        on_epoch: Called with each epoch's log row.
    """

    from pointcrack3d.detect import resolve_device
    from pointcrack3d.features import FeatureNormalizer
    from pointcrack3d.model import PointConvSegNet, feature_channels

    out = Path(out_dir)
    start_from, config = _open_run(out, resume, init, config)
    tc = config.train
    if tc.threads > 0:
        torch.set_num_threads(tc.threads)
    device = resolve_device(tc.device)
    # Data: the split and the tiles are a pure function of the seed, so resume rebuilds them.
    given = None
    if start_from is not None and start_from.features:
        given = FeatureNormalizer.from_dict(start_from.normalizer)
    train_tiles, val_tiles, normalizer, val_clouds = prepare_data(clouds, config, given)
    pos = float(train_tiles.labels.mean())
    torch.manual_seed(tc.seed)
    if start_from is not None:
        model = start_from.model.to(device)
    else:
        channels = feature_channels(config.model.features)
        model = PointConvSegNet(channels, config.model, pos_fraction=pos).to(device)
    optim, sched, start, best_f1 = _optimiser(model, config, out, resume, device)
    log_path, best_path = out / "log.csv", out / "model.safetensors"
    meta = _run_meta(
        clouds, (train_tiles, val_tiles), pos, config, start_from, init or out / "init.safetensors"
    )
    norm = normalizer.to_dict() if normalizer is not None else {}
    writer = _tensorboard(out / "tb")
    end = tc.epochs if stop_after is None else min(tc.epochs, start + stop_after)
    for epoch in range(start, end):
        row, val = _run_epoch(
            model, optim, sched, (train_tiles, val_tiles), config, epoch, progress
        )
        _log_row(log_path, writer, row)
        # The best model is the one with the best F1 at its own best threshold, which detect
        # then uses (the F1 at 0.5 ranks models by a threshold they will not be run at).
        f1 = val["best_f1"] if not math.isnan(val["best_f1"]) else -row["train_loss"]
        extra = {"epoch": epoch + 1, "val": val}
        if not math.isnan(val["threshold"]):
            extra.update(tile_threshold=val["threshold"], threshold_val_f1=val["best_f1"])
        bundle = ModelBundle(
            model,
            tuple(config.model.features),
            norm,
            config.tile,
            meta={**meta, **extra},
            detection=_kept_threshold(val),
        )
        if f1 > best_f1 or not best_path.exists():
            best_f1 = f1
            save_model(bundle, best_path, overwrite=True)
        save_model(bundle, out / "last.safetensors", overwrite=True)
        _save_checkpoint(out / "last.ckpt", model, optim, sched, epoch + 1, best_f1)
        if on_epoch is not None:
            on_epoch(row)
    if writer is not None:
        writer.close()
    if end == tc.epochs and val_clouds:
        _calibrate_best(best_path, val_clouds, config)
    return best_path


def _run_meta(clouds, tiles, pos: float, config: Config, start_from, init: Path) -> dict:
    """The model file's metadata that every epoch of a run shares."""
    meta = {
        "trained_on": [str(c.meta.get("path", "<memory>")) for c in clouds],
        "train_tiles": len(tiles[0]),
        "val_tiles": len(tiles[1]),
        "pos_fraction": pos,
        "config": config_to_dict(config),
    }
    if start_from is not None:
        meta["init"] = {"path": str(init), "meta": start_from.meta}
    return meta


def _run_epoch(model, optim, sched, tiles, config: Config, epoch: int, progress: bool):
    """One epoch of training on ``tiles[0]`` and validation on ``tiles[1]``: its log row
    and the validation scores."""
    from tqdm import tqdm

    from pointcrack3d.detect import resolve_device

    tc = config.train
    device = resolve_device(tc.device)
    t0 = time.perf_counter()
    rng = np.random.default_rng([tc.seed, 1000 + epoch])
    torch.manual_seed(tc.seed * 100_003 + epoch)

    def bar(steps):
        label = f"epoch {epoch + 1}/{tc.epochs}"
        return tqdm(steps, desc=label, disable=not progress, leave=False)

    train_loss = _train_epoch(model, optim, tiles[0], config, rng, device, bar)
    lr = optim.param_groups[0]["lr"]
    sched.step()
    val = _evaluate(model, tiles[1], config, device)
    row = {"epoch": epoch + 1, "lr": lr, "train_loss": train_loss, "val_loss": val["val_loss"],
           "val_precision": val["precision"], "val_recall": val["recall"], "val_f1": val["f1"],
           "val_threshold": val["threshold"], "val_best_f1": val["best_f1"],
           "seconds": time.perf_counter() - t0}  # fmt: skip
    return row, val


def _calibrate_best(path: Path, val_clouds: Sequence[PointCloud], config: Config) -> None:
    """Choose the detection values of the model at ``path`` on the validation clouds."""
    from pointcrack3d.calibrate import calibrate_detection
    from pointcrack3d.model.file import load_model

    best = load_model(path)
    params, record = calibrate_detection(best, val_clouds, config)
    best = replace(best, detection=params, meta={**best.meta, "calibration": record})
    save_model(best, path, overwrite=True)


def load_init(path: str | Path, config: Config) -> tuple[ModelBundle, Config]:
    """The model to fine-tune and ``config`` with its tile and model sections (see
    :func:`train_model`'s ``init``)."""
    from pointcrack3d.features import FeatureNormalizer
    from pointcrack3d.model.file import load_model

    path = Path(path)
    bundle = load_model(path)
    if getattr(bundle.model, "pointwise", False):
        raise BadInputError(path, "--init needs a network's model file, not a baseline's")
    model_cfg = bundle.model.config
    if tuple(bundle.features) != tuple(model_cfg.features):
        raise BadInputError(path, "the model's features and its architecture disagree")
    if bundle.features:  # the per-scan rule is the feature scaling's, which the run keeps
        scaling = FeatureNormalizer.from_dict(bundle.normalizer).scan_scaling
        model_cfg = replace(model_cfg, scan_scaling=scaling)
    return bundle, replace(config, tile=bundle.tile, model=model_cfg)


def _save_checkpoint(path: Path, model, optim, sched, epoch: int, best_f1: float) -> None:
    """Save the weights and the optimiser's and scheduler's state, atomically."""
    from pointcrack3d.io.atomic import atomic_path

    state = {
        "model": model.state_dict(),
        "optimizer": optim.state_dict(),
        "scheduler": sched.state_dict(),
        "epoch": epoch,
        "best_f1": best_f1,
    }
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(state, tmp)


def _tensorboard(folder: Path):
    """A TensorBoard writer, or None when the tensorboard extra is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(folder))

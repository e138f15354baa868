"""Point refinement: a second look at each likely crack point (not in the paper).

The network scores a tile's down-sampled points and every input point takes the score of the
sample that stands for it (:mod:`pointcrack3d.merge`), so all points of one voxel share a
probability: at 2048 points per 0.5 m tile a voxel is about a centimetre across, and the rock
beside a crack a few millimetres wide scores as the crack. Its clusters then hold more surface
than crack and hit no crack (paper §IV-C, α = 0.5).

The refiner scores again each point whose probability reaches ``floor``, from what the network
cannot see at its own resolution: the point's input features (colour, intensity, shape
descriptors) against the mean of its ``k`` nearest neighbours', and the network's log-odds at
the point, averaged and at their highest over those neighbours. It is a small MLP
(:class:`PointRefiner`) fitted on labelled scans when a model is calibrated with
``train.refine`` (``calibrate --refine try|keep``; :func:`cross_fitted`), kept only if the
detection values chosen with it find more cracks, or as many more precisely (``keep``: anyway),
carried in the model file, and run by detection after the network (:func:`refine_probs`).
A point's refined probability is the refiner's score averaged with the network's probability,
``network_weight`` (0.5) of the network's: the two err on different points (the network on
the rock beside a crack, the refiner on crack points whose surroundings look like rock), and
on the calibration scans of the default model the mean found as many cracks as either alone,
more precisely. Points below ``floor`` keep the network's probability.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from pointcrack3d.errors import ModelFileError

#: Probability from which a point is scored again.
REFINE_FLOOR = 0.4
#: Neighbours a point is compared with.
REFINE_K = 32
#: Hidden layer widths of the refiner.
REFINE_HIDDEN = (32, 32)
#: Share of the network's probability in a refined point's (the rest is the refiner's score).
REFINE_NETWORK_WEIGHT = 0.5
#: Candidate points whose neighbourhoods are gathered at once (bounds the memory).
_CHUNK = 65536
#: Side in metres of the cubes by which candidate points are ordered into chunks.
_CHUNK_CUBE = 0.25


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def refine_features(
    xyz: np.ndarray, probs: np.ndarray, feats, index: np.ndarray, k: int = REFINE_K
) -> np.ndarray:
    """What the refiner sees of the points ``index``, (len(index), 3 + 2C) float32.

    Columns: the network's log-odds at the point, their mean and maximum over its ``k``
    nearest points (itself included), then the point's C input features and the same minus
    their mean over those neighbours. ``feats`` is a
    :class:`~pointcrack3d.tiling.CloudFeatures` of the cloud (anything with ``take`` and
    ``n_columns``), or None for a model without input features (C = 0).
    """
    from pykdtree.kdtree import KDTree

    index = np.asarray(index, dtype=np.int64).reshape(-1)
    n_cols = 0 if feats is None else int(feats.n_columns)
    out = np.empty((index.size, 3 + 2 * n_cols), np.float32)
    if index.size == 0:
        return out
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    k = max(1, min(int(k), xyz.shape[0]))
    tree = KDTree(xyz)
    probs = np.asarray(probs)
    # Chunks of nearby points, whatever the order of the cloud: their neighbourhoods overlap,
    # and each chunk computes the features of its neighbours once.
    cube = np.floor((xyz[index] - xyz[index].min(axis=0)) / _CHUNK_CUBE).astype(np.int64)
    order = np.lexsort((cube[:, 2], cube[:, 1], cube[:, 0]))
    del cube
    for start in range(0, index.size, _CHUNK):
        rows = order[start : start + _CHUNK]
        part = index[rows]
        _, near = tree.query(xyz[part], k=k)
        near = np.asarray(near, dtype=np.int64).reshape(part.size, k)
        around = _logit(probs[near])  # per chunk: no float64 copies of the whole cloud
        out[rows, 0] = _logit(probs[part])
        out[rows, 1] = around.mean(axis=1)
        out[rows, 2] = around.max(axis=1)
        if n_cols:
            # Each neighbour's features once (neighbourhoods overlap): descriptors cost most.
            used, where = np.unique(near, return_inverse=True)
            values = feats.take(used).astype(np.float64)
            mean = values[where.reshape(part.size, k)].mean(axis=1)
            # A point is among its own neighbours (but for exact duplicates of it).
            at = np.minimum(np.searchsorted(used, part), used.size - 1)
            own = values[at]
            missing = used[at] != part
            if missing.any():
                own[missing] = feats.take(part[missing])
            out[rows, 3 : 3 + n_cols] = own
            out[rows, 3 + n_cols :] = own - mean
    return out


class PointRefiner(nn.Module):
    """MLP from :func:`refine_features` rows to a crack logit, standardising its input.

    Args:
        n_inputs: Columns of the features.
        hidden: Widths of the hidden layers.
        floor: Probability from which detection scores a point again.
        k: Neighbours of each point in its features.
        network_weight: Share of the network's probability in a refined point's
            (:meth:`combine`); a model file without it holds a refiner made before the mean,
            which stands alone (0).
    """

    def __init__(
        self,
        n_inputs: int,
        hidden: Sequence[int] = REFINE_HIDDEN,
        floor: float = REFINE_FLOOR,
        k: int = REFINE_K,
        network_weight: float = REFINE_NETWORK_WEIGHT,
    ) -> None:
        super().__init__()
        if not 0.0 <= float(network_weight) <= 1.0:
            raise ValueError(f"network_weight must be in [0, 1], got {network_weight!r}")
        self.hparams = {
            "n_inputs": int(n_inputs),
            "hidden": [int(h) for h in hidden],
            "floor": float(floor),
            "k": int(k),
            "network_weight": float(network_weight),
        }
        self.register_buffer("mean", torch.zeros(int(n_inputs)))
        self.register_buffer("scale", torch.ones(int(n_inputs)))
        layers: list[nn.Module] = []
        width = int(n_inputs)
        for h in hidden:
            layers += [nn.Linear(width, int(h)), nn.ReLU()]
            width = int(h)
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)

    @classmethod
    def from_hparams(cls, hparams: dict[str, Any]) -> PointRefiner:
        return cls(
            hparams["n_inputs"],
            hparams["hidden"],
            hparams["floor"],
            hparams["k"],
            hparams.get("network_weight", 0.0),
        )

    @property
    def floor(self) -> float:
        return float(self.hparams["floor"])

    @property
    def k(self) -> int:
        return int(self.hparams["k"])

    @property
    def network_weight(self) -> float:
        return float(self.hparams["network_weight"])

    def combine(self, probs: np.ndarray, scores: np.ndarray) -> np.ndarray:
        """Refined probabilities, (M,) float32: the network's ``probs`` at the points averaged
        with the refiner's ``scores`` there, ``network_weight`` of the network's."""
        w = self.network_weight
        out = w * np.asarray(probs, np.float64) + (1.0 - w) * np.asarray(scores, np.float64)
        return out.astype(np.float32)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, n_inputs) features → (M,) logits."""
        return self.mlp((x - self.mean) / self.scale).squeeze(-1)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(M,) float32 crack probabilities of feature rows."""
        with torch.inference_mode():
            logits = self(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)))
        return torch.sigmoid(logits).numpy().astype(np.float32)


def fit_refiner(
    x: np.ndarray,
    y: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    hidden: Sequence[int] = REFINE_HIDDEN,
    floor: float = REFINE_FLOOR,
    k: int = REFINE_K,
    max_rows: int = 80000,
    epochs: int = 30,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
) -> PointRefiner:
    """A :class:`PointRefiner` fitted to feature rows ``x`` (M, C) and crack truth ``y`` (M,).

    At most ``max_rows`` rows, drawn at random (seeded), are used; Adam on the binary cross
    entropy (each row weighted by ``weights``, default 1), ``epochs`` passes in shuffled
    batches. The same inputs and seed give the same weights.
    """
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=bool).reshape(-1)
    if x.ndim != 2 or x.shape[0] != y.size:
        raise ValueError(f"x must be (M, C) with M = len(y) = {y.size}, got {x.shape}")
    w = np.ones(y.size, np.float32) if weights is None else np.asarray(weights, np.float32)
    gen = np.random.default_rng(seed)
    if x.shape[0] > max_rows:
        keep = np.sort(gen.choice(x.shape[0], max_rows, replace=False))
        x, y, w = x[keep], y[keep], w[keep]
    with torch.random.fork_rng(devices=[]):  # the caller's torch random state is left alone
        torch.manual_seed(seed)
        refiner = PointRefiner(x.shape[1], hidden, floor, k)
    if x.shape[0] == 0:
        return refiner.eval()
    xt = torch.from_numpy(x)
    yt = torch.from_numpy(y.astype(np.float32))
    wt = torch.from_numpy(w.reshape(-1))
    refiner.mean.copy_(xt.mean(dim=0))
    refiner.scale.copy_(xt.std(dim=0, unbiased=False).clamp_min(1e-6))
    optimizer = torch.optim.Adam(refiner.parameters(), lr=lr)
    loss_fn = nn.BCEWithLogitsLoss(reduction="none")
    refiner.train()
    for _ in range(epochs):
        order = torch.from_numpy(gen.permutation(x.shape[0]))
        for start in range(0, x.shape[0], batch_size):
            batch = order[start : start + batch_size]
            optimizer.zero_grad()
            loss = (loss_fn(refiner(xt[batch]), yt[batch]) * wt[batch]).mean()
            loss.backward()
            optimizer.step()
    return refiner.eval()


def candidates(probs: np.ndarray, floor: float = REFINE_FLOOR) -> np.ndarray:
    """Indices of the points the refiner scores again: probability at or above ``floor``."""
    return np.flatnonzero(np.asarray(probs) >= floor)


def refine_probs(xyz: np.ndarray, probs: np.ndarray, feats, refiner: PointRefiner) -> np.ndarray:
    """``probs`` with every point at or above the refiner's floor scored again
    (:meth:`PointRefiner.combine`), (N,) float32."""
    out = np.asarray(probs, dtype=np.float32).copy()
    index = candidates(out, refiner.floor)
    if index.size:
        rows = refine_features(xyz, probs, feats, index, refiner.k)
        for start in range(0, index.size, _CHUNK):
            part = index[start : start + _CHUNK]
            out[part] = refiner.combine(out[part], refiner.predict(rows[start : start + _CHUNK]))
    return out


def refiner_state(refiner: PointRefiner | None) -> dict[str, torch.Tensor]:
    """The refiner's tensors under ``refiner.`` keys (none without one), for the model file."""
    if refiner is None:
        return {}
    return {f"refiner.{k}": v.detach().cpu().contiguous() for k, v in refiner.state_dict().items()}


def refiner_from_state(
    hparams: dict[str, Any] | None, state: dict[str, torch.Tensor], path: Any = None
) -> PointRefiner | None:
    """The refiner a model file holds (None when it holds none); its keys leave ``state``."""
    keys = [k for k in state if k.startswith("refiner.")]
    if hparams is None:
        if keys:
            raise ModelFileError(path, "refiner weights without refiner hyper-parameters")
        return None
    own = {k[len("refiner.") :]: state.pop(k) for k in keys}
    refiner = PointRefiner.from_hparams(hparams)
    refiner.load_state_dict(own, strict=True)
    return refiner.eval()


def cross_fitted(
    rows: Sequence[np.ndarray],
    truth: Sequence[np.ndarray],
    weights: Sequence[np.ndarray] | None = None,
    seed: int = 0,
) -> tuple[PointRefiner, list[np.ndarray]] | None:
    """A refiner fitted on every scan's rows, and each scan's rows scored by one fitted
    without it, so that detection values chosen on the scores are chosen as on new scans.

    ``rows[i]`` are scan i's :func:`refine_features`, ``truth[i]`` whether each is a crack
    point, ``weights[i]`` their weights in the loss (default 1). The scans are split in two
    halves (even and odd positions); each half is scored by a refiner fitted on the other.
    None when there are fewer than two scans or either half has no crack point or no surface
    point to learn from.
    """
    n = len(rows)
    halves = [list(range(0, n, 2)), list(range(1, n, 2))]
    if n < 2:
        return None
    for half in halves:
        y = np.concatenate([truth[i] for i in half])
        if not y.any() or y.all():
            return None
    if weights is None:
        weights = [np.ones(len(t), np.float32) for t in truth]

    def fit(part: Sequence[int]) -> PointRefiner:
        return fit_refiner(
            np.concatenate([rows[i] for i in part]),
            np.concatenate([truth[i] for i in part]),
            weights=np.concatenate([weights[i] for i in part]),
            seed=seed,
        )

    scores: list[np.ndarray] = [np.empty(0, np.float32)] * n
    for k, half in enumerate(halves):
        refiner = fit(halves[1 - k])
        for i in half:
            scores[i] = refiner.predict(rows[i])
    return fit(range(n)), scores

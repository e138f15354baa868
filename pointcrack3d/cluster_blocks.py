"""Clustering the crack candidates of a block-by-block run a batch of whole components at a time.

:func:`~pointcrack3d.cluster.cluster_cracks` needs every candidate (point at or above Δ_H) of the
scan at once. Its steps up to the gap joining never look beyond a *component*: a connected
component of the candidates linked by steps of at most Δ_r. Single linkage of the seeds stays
inside one, and so does the geodesic growth, whose chains are chains of candidates. So:

1. Each block's core candidates are linked within the block (:func:`euclidean_clusters`) as the
   block is done, and kept in temporary files; the candidates within Δ_r of the block's faces
   (its *shell*) are kept in memory too. Any step of at most Δ_r that crosses a face joins two
   shell points, so single linkage of all shell points together joins the blocks' local
   components into the scan's components.
2. Whole components are put in batches of at most ``budget`` candidates (a larger component
   alone in its own), and each batch, its points in scan order, goes through the seeds, the
   growth and the pieces' ends for the gap joining: what the whole scan's run computes for
   those points, the same numbers.
3. The pieces of all batches are numbered as the whole run numbers them (by their
   lexicographically smallest seed point, or their first point without seeded growth), joined
   across gaps from their ends, and given ids by size with the whole run's tie rule.

So the crack ids equal the whole run's, and memory holds one batch (at least the largest
component), the shells, and the reached candidates' index, label and probability. Trace
splitting (``split_angle``) looks at each crack's points alone, so it runs on the crack points
at the end, as the whole run does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pointcrack3d.cluster import mean_probabilities
from pointcrack3d.config import DetectionParams
from pointcrack3d.joining import joinable_ends, match_ends
from pointcrack3d.linkage import _grow_ranked, euclidean_clusters
from pointcrack3d.splitting import split_traces
from pointcrack3d.stream import append_raw

#: Bytes a candidate takes at the peak of clustering a batch (measured, ~130, and a margin).
BYTES_PER_CANDIDATE = 160
_COLUMNS = (("index", np.int64, ()), ("xyz", np.float64, (3,)), ("prob", np.float32, ()))


def _read(path: Path, dtype, shape: tuple) -> np.ndarray:
    if not path.exists():
        return np.zeros((0, *shape), dtype)
    return np.fromfile(path, dtype=dtype).reshape((-1, *shape))


class CandidateStore:
    """The crack candidates of a block-by-block run, block by block, on disk (module docstring).

    Args:
        folder: A scratch folder of its own.
        params: The detection values (Δ_H, Δ_r, Δ_S, gap joining, Δ_n, Δ_p).
    """

    def __init__(self, folder: Path, params: DetectionParams) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.params = params
        self.n = 0
        self._blocks = 0
        self._nodes = 0
        self._node_sizes: list[np.ndarray] = []
        self._node_seeds: list[np.ndarray] = []
        self._shell_xyz: list[np.ndarray] = []
        self._shell_node: list[np.ndarray] = []

    def _path(self, what: str, key: int) -> Path:
        return self.folder / f"{what}_{key}.bin"

    def add(
        self, index: np.ndarray, xyz: np.ndarray, prob: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> None:
        """Keep one block's core candidates: scan ``index``, ``xyz``, ``prob``; the block's core
        is the box ``[lo, hi)`` (every point of it lies inside, to rounding)."""
        if len(index) == 0:
            return
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        radius = self.params.radius
        local = euclidean_clusters(xyz, radius)
        k = int(local.max()) + 1
        node = local + self._nodes
        b = self._blocks
        for (name, dtype, _), values in zip(_COLUMNS, (index, xyz, prob), strict=True):
            append_raw(self._path(name, b), np.asarray(values, dtype))
        append_raw(self._path("node", b), node.astype(np.int64))
        self._node_sizes.append(np.bincount(local, minlength=k))
        if self.params.seeded:
            self._node_seeds.append(
                np.bincount(local, weights=prob >= self.params.seed_threshold, minlength=k) > 0
            )
        margin = radius * (1 + 1e-6) + 1e-9
        shell = ((xyz - lo <= margin) | (hi - xyz <= margin)).any(axis=1)
        self._shell_xyz.append(xyz[shell])
        self._shell_node.append(node[shell])
        self._nodes += k
        self._blocks += 1
        self.n += len(index)

    def _components(self) -> np.ndarray:
        """The scan's component of each local component (node)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        xyz = np.concatenate(self._shell_xyz) if self._shell_xyz else np.zeros((0, 3))
        node = np.concatenate(self._shell_node) if self._shell_node else np.zeros(0, np.int64)
        self._shell_xyz, self._shell_node = [], []
        if len(xyz) == 0:
            return np.arange(self._nodes)
        linked = euclidean_clusters(xyz, self.params.radius)
        order = np.lexsort((node, linked))
        same = linked[order][1:] == linked[order][:-1]
        a, b = node[order][:-1][same], node[order][1:][same]
        graph = coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(self._nodes,) * 2)
        return connected_components(graph, directed=False)[1]

    def _batches(self, comp: np.ndarray, budget: int) -> np.ndarray:
        """Batch of each component (-1: none, it holds no seed), whole components in order."""
        sizes = np.bincount(comp, weights=np.concatenate(self._node_sizes)).astype(np.int64)
        keep = sizes > 0
        if self.params.seeded:
            keep &= np.bincount(comp, weights=np.concatenate(self._node_seeds)) > 0
        batch = np.full(sizes.size, -1, dtype=np.int64)
        current, filled = 0, 0
        for c in np.flatnonzero(keep):
            if filled and filled + sizes[c] > budget:
                current, filled = current + 1, 0
            batch[c] = current
            filled += int(sizes[c])
        return batch

    def cluster(self, budget: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Crack ids of the candidates, as :func:`~pointcrack3d.cluster.cluster_cracks` of all
        of them would give.

        Args:
            budget: Most candidates in one batch (a larger component makes a batch alone).

        Returns:
            ``(index, xyz, prob, crack_id)`` of the points in a crack, in scan order.
        """
        if self.n == 0:
            return _empty()
        comp = self._components()
        batch_of = self._batches(comp, budget)[comp]
        n_batches = int(batch_of.max(initial=-1)) + 1
        for b in range(self._blocks):  # rows to their batch's files
            batch = batch_of[_read(self._path("node", b), np.int64, ())]
            cols = [_read(self._path(n, b), d, s) for n, d, s in _COLUMNS]
            order = np.argsort(batch, kind="stable")
            starts = np.searchsorted(batch[order], np.arange(n_batches + 1))
            for k in range(n_batches):
                rows = order[starts[k] : starts[k + 1]]
                for (name, _, _), values in zip(_COLUMNS, cols, strict=True):
                    append_raw(self._path("batch_" + name, k), values[rows])
            for name in ("node", *(c[0] for c in _COLUMNS)):
                self._path(name, b).unlink()
        pieces = [self._pieces(k) for k in range(n_batches)]
        return self._assemble(pieces)

    def _load_batch(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        index, xyz, prob = (_read(self._path("batch_" + n, k), d, s) for n, d, s in _COLUMNS)
        order = np.argsort(index, kind="stable")
        return index[order], xyz[order], prob[order]

    def _pieces(self, k: int) -> dict:
        """Batch ``k`` through the seeds, the growth and the pieces' ends."""
        p = self.params
        index, pts, prob = self._load_batch(k)
        if p.seeded:
            seed = prob >= p.seed_threshold
            seed_labels = euclidean_clusters(pts[seed], p.radius)
            labels = _grow_ranked(pts, np.flatnonzero(seed), seed_labels, p.radius)[0]
            reached = labels >= 0
            index, pts, prob, labels = index[reached], pts[reached], prob[reached], labels[reached]
            key = _lex_min(pts[seed[reached]], labels[seed[reached]], int(labels.max()) + 1)
        else:
            labels = euclidean_clusters(pts, p.radius)
            n = int(labels.max()) + 1
            key = np.full(n, np.iinfo(np.int64).max)
            np.minimum.at(key, labels, index)
        n = int(labels.max()) + 1
        sizes = np.bincount(labels, minlength=n)
        if p.join_gap > 0:
            ends, dirs = joinable_ends(pts, labels, sizes)
        else:
            ends = dirs = np.full((n, 2, 3), np.nan)
        for name, values in (("index", index), ("label", labels), ("xyz", pts), ("prob", prob)):
            np.save(self._path("reached_" + name, k).with_suffix(".npy"), values)
        return {
            "key": key,
            "lex": _lex_min(pts, labels, n),
            "sizes": sizes,
            "ends": ends,
            "dirs": dirs,
        }

    def _reached(self, k: int, name: str) -> np.ndarray:
        return np.load(self._path("reached_" + name, k).with_suffix(".npy"))

    def _assemble(self, pieces: list[dict]) -> tuple[np.ndarray, ...]:
        p = self.params
        if not pieces:
            return _empty()
        key = np.concatenate([q["key"] for q in pieces])
        if key.ndim == 2:  # seeded: pieces by their lexicographically smallest seed point
            by_rank = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
        else:  # by their first point in scan order
            by_rank = np.argsort(key, kind="stable")
        n = len(key)
        rank_of = np.empty(n, np.int64)  # the whole run's label of each piece (in batch order)
        rank_of[by_rank] = np.arange(n)
        offsets = np.cumsum([0] + [len(q["sizes"]) for q in pieces])
        sizes = np.concatenate([q["sizes"] for q in pieces])[by_rank]
        lex = np.concatenate([q["lex"] for q in pieces])[by_rank]
        group = np.arange(n)
        if p.join_gap > 0:
            ends = np.concatenate([q["ends"] for q in pieces])[by_rank]
            dirs = np.concatenate([q["dirs"] for q in pieces])[by_rank]
            group = match_ends(ends, dirs, sizes, p.join_gap, p.join_angle)

        def final(k: int) -> np.ndarray:
            return group[rank_of[self._reached(k, "label") + offsets[k]]]

        n_groups = int(group.max()) + 1
        g_sizes = np.bincount(group, weights=sizes, minlength=n_groups)
        big = g_sizes >= p.min_points
        if p.min_mean_prob > 0:  # the mean probability summed in scan order, as the whole run
            batches = range(len(pieces))
            order = np.argsort(np.concatenate([self._reached(k, "index") for k in batches]),
                               kind="stable")  # fmt: skip
            label = np.concatenate([final(k) for k in batches])[order]
            prob = np.concatenate([self._reached(k, "prob") for k in batches])[order]
            big &= mean_probabilities(label, prob) >= p.min_mean_prob
            del order, label, prob
        # ids by size, largest first, ties to the smaller smallest point (as _ids_by_size)
        first = _lex_min(lex, group, n_groups)
        kept = np.flatnonzero(big)
        kept = kept[np.lexsort((first[kept, 2], first[kept, 1], first[kept, 0], -g_sizes[kept]))]
        new_id = np.zeros(n_groups, dtype=np.int32)
        new_id[kept] = np.arange(1, kept.size + 1, dtype=np.int32)
        parts = [[], [], [], []]
        for k in range(len(pieces)):
            ids = new_id[final(k)]
            crack = ids > 0
            for out, values in zip(
                parts,
                (self._reached(k, "index"), self._reached(k, "xyz"), self._reached(k, "prob"), ids),
                strict=True,
            ):
                out.append(values[crack])
        index, xyz, prob, ids = (np.concatenate(v) for v in parts)
        order = np.argsort(index, kind="stable")
        index, xyz, prob, ids = index[order], xyz[order], prob[order], ids[order]
        if p.split_angle and ids.size:  # it looks at each crack's points alone
            ids = split_traces(xyz, ids, p.split_angle, p.min_points)
        return index, xyz, prob, ids


def _lex_min(pts: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Per label 0..n-1, its lexicographically smallest (x, y, z) point (inf where none)."""
    out = np.full((n, 3), np.inf)
    if len(pts) == 0:
        return out
    lex = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    first = np.full(n, lex.size, dtype=np.int64)
    np.minimum.at(first, labels[lex], np.arange(lex.size))
    has = first < lex.size
    out[has] = pts[lex[first[has]]]
    return out


def _empty() -> tuple[np.ndarray, ...]:
    return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros(0, np.int32)

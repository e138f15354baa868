"""A crack's skeleton in its own plane: the opening mask, the main trace and its branches, and
how the traces run on through the junctions.

The crack's points, projected onto its plane (n, 2), are rasterised into an *opening mask*
(:mod:`pointcrack3d.measure`, step 2). The **main trace** is the cheapest path between the ends of
the mask's geodesic diameter where a step costs its length / D², D being the distance to the
mask edge, so it follows the mid-line (step 3). **Branches** are added one at a time: the open
pixel farthest from the skeleton so far along the mask (geodesic distance) starts one when it
lies more than max(:data:`BRANCH_MIN`, 2 D + δ) beyond the opening where it would join (D at
that point), and the branch is the cheapest path from it back to the skeleton; at most
:data:`MAX_BRANCHES`. Bulges of a wide crack are not branches.

**Junctions** are the points where branches join; junctions closer than max(2 D, 2 δ) are one.
Each *arm* leaving a junction has a direction: towards its point :data:`DIRECTION_REACH` (at
most its length) away along it. At a junction, arms are paired greedily, the most nearly
continuing pair first, when one continues the other to within an angle: a paired pair is one
trace running on through the junction. :func:`crack_groups` then gives two traces that cross at
a junction (two pairs there) their own cracks, and joins every unpaired arm (a branch, or the
other arm of a bend) to the longest trace it meets; where no arm at a junction is paired, its
arms are one crack.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numba
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["Skeleton", "crack_groups", "skeleton_2d"]

#: Shortest branch in metres beyond the opening it joins.
BRANCH_MIN = 0.05
#: Most branches per crack.
MAX_BRANCHES = 16
#: Farthest in metres along an arm that its direction at a junction looks.
DIRECTION_REACH = 0.08

#: Pixels per crack above which the raster is made coarser (bounds time and memory).
MAX_PIXELS = 400_000


#: Cells of a crack's bounding raster up to which its open pixels are marked on it (bytes).
MAX_RASTER = 32_000_000

#: Projected points closer than this (metres) are merged before measuring.
DEDUPE = 1e-4


#: Tree queries of at least this many points run on every core (smaller ones are not worth it).
PARALLEL_QUERY = 20_000


def _workers(n: int) -> int:
    return -1 if n >= PARALLEL_QUERY else 1


def _smooth(path: np.ndarray, half: int) -> np.ndarray:
    """Moving average over +-half samples, shrinking symmetrically at the ends, (n, 2)."""
    n = path.shape[0]
    if n < 3 or half < 1:
        return path
    i = np.arange(n)
    k = np.minimum(np.minimum(i, n - 1 - i), half)
    s = np.vstack([np.zeros((1, 2)), np.cumsum(path, axis=0)])
    return (s[i + k + 1] - s[i - k]) / (2 * k + 1)[:, None]


@numba.njit(cache=True, nogil=True)
def _keep_vertices(path: np.ndarray, tol: float) -> np.ndarray:  # pragma: no cover - compiled
    """Douglas-Peucker on a polyline (m, 2): True at the vertices kept (the ends always); each
    vertex dropped lies within ``tol`` of the segment between the kept ones around it."""
    m = path.shape[0]
    keep = np.zeros(m, dtype=np.bool_)
    if m == 0:
        return keep
    keep[0] = keep[m - 1] = True
    stack = np.empty((m, 2), dtype=np.int64)
    stack[0, 0], stack[0, 1] = 0, m - 1
    top = 1
    while top > 0:
        top -= 1
        a, b = stack[top, 0], stack[top, 1]
        if b - a < 2:
            continue
        ax, ay = path[a, 0], path[a, 1]
        dx, dy = path[b, 0] - ax, path[b, 1] - ay
        seg = dx * dx + dy * dy
        worst, at = -1.0, -1
        for i in range(a + 1, b):
            px, py = path[i, 0] - ax, path[i, 1] - ay
            t = 0.0 if seg == 0.0 else min(1.0, max(0.0, (px * dx + py * dy) / seg))
            ex, ey = px - t * dx, py - t * dy
            d = ex * ex + ey * ey
            if d > worst:
                worst, at = d, i
        if worst > tol * tol:
            keep[at] = True
            stack[top, 0], stack[top, 1] = a, at
            stack[top + 1, 0], stack[top + 1, 1] = at, b
            top += 2
    return keep


def simplify(path: np.ndarray, tol: float) -> np.ndarray:
    """The vertices of polyline ``path`` (m, 2) that Douglas-Peucker keeps at tolerance
    ``tol`` (metres): every vertex dropped lies within ``tol`` of the simplified line."""
    path = np.ascontiguousarray(path, dtype=np.float64)
    return path[_keep_vertices(path, float(tol))]


class _Mask(NamedTuple):
    """Open pixels of side ``h`` of a projected crack: their keys (row * ``width`` + column,
    sorted) and centres (m, 2), in coordinates shifted by ``shift`` from the projections'."""

    keys: np.ndarray
    xy: np.ndarray
    width: int
    h: float
    shift: np.ndarray

    def centres(self, keys: np.ndarray) -> np.ndarray:
        return _centres(keys, self.width, self.h)


def _centres(keys: np.ndarray, width: int, h: float) -> np.ndarray:
    """Centres (m, 2) of the pixels of side ``h`` with keys row * ``width`` + column."""
    return np.column_stack(((keys // width + 0.5) * h, (keys % width + 0.5) * h))


def _dedupe(q: np.ndarray) -> np.ndarray:
    """``q`` with points that project within :data:`DEDUPE` of each other (deep cracks) once,
    in row order."""
    grid = np.round(q / DEDUPE).astype(np.int64)
    grid -= grid.min(axis=0) if len(grid) else 0
    key = grid[:, 0] * (int(grid[:, 1].max(initial=0)) + 1) + grid[:, 1]
    return q[np.unique(key, return_index=True)[1]]


def _open_mask(
    q: np.ndarray, h: float, rho: float, max_raster: int = MAX_RASTER
) -> tuple[_Mask, cKDTree]:
    """Pixels of side ``h`` whose centre lies nearer than ``rho`` (1 + 1e-9) to a point of
    ``q``, and the tree of the shifted points (which also gathers the width stations' points).
    ``max_raster``: most cells of the bounding raster to mark them on (else they are sorted)."""
    # Candidate pixels around each point's pixel: only offsets whose centre can come within
    # rho of some point of the home pixel.
    k = int(math.ceil(rho / h)) + 1
    ij = np.floor(q / h).astype(np.int64)
    lo = ij.min(axis=0) - k - 2
    ij -= lo
    width = int(ij[:, 1].max()) + k + 3
    di, dj = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
    gap = np.maximum(np.abs(di) - 0.5, 0.0) ** 2 + np.maximum(np.abs(dj) - 0.5, 0.0) ** 2
    near = gap * h * h <= (rho * (1 + 1e-6)) ** 2
    shift = lo * h
    moved = q - shift
    bound = rho * (1 + 1e-9)
    cells = (int(ij[:, 0].max()) + k + 3) * width
    # Each open pixel once: marked on the raster where it is small enough, else sorted out.
    seen = np.zeros(cells if cells <= max_raster else 0, dtype=np.bool_)
    found = _pixels_near(moved, ij, di[near], dj[near], width, h, bound * bound, seen)
    keys = np.flatnonzero(seen) if seen.size else np.unique(found)
    return _Mask(keys, _centres(keys, width, h), width, h, shift), cKDTree(moved)


@numba.njit(cache=True, nogil=True)
def _pixels_near(q, ij, di, dj, width, h, bound2, seen):  # pragma: no cover - compiled
    """Keys of the pixels (of side ``h``; row ``ij[i, 0] + di``, column ``ij[i, 1] + dj``)
    whose centre lies nearer than sqrt(``bound2``) to a point ``q[i]``: marked in ``seen``
    (indexed by key) when it has cells, else returned, once per point that reaches them."""
    out = np.empty(0 if seen.size else q.shape[0] * di.size, dtype=np.int64)
    m = 0
    for i in range(q.shape[0]):
        for t in range(di.size):
            r, c = ij[i, 0] + di[t], ij[i, 1] + dj[t]
            dx, dy = q[i, 0] - (r + 0.5) * h, q[i, 1] - (c + 0.5) * h
            if dx * dx + dy * dy < bound2:
                if seen.size:
                    seen[r * width + c] = True
                else:
                    out[m] = r * width + c
                    m += 1
    return out[:m]


def _edge_distance(mask: _Mask, nb: np.ndarray) -> np.ndarray:
    """Distance of each open pixel's centre to the mask edge: to the nearest closed pixel
    next to an open one, less half a pixel (``nb``: the :func:`_neighbour_table`)."""
    four = np.array([-mask.width, -1, 1, mask.width])  # columns 1, 3, 4, 6 of the table
    ring = np.unique((mask.keys[:, None] + four[None, :])[nb[:, [1, 3, 4, 6]] < 0])
    return (
        cKDTree(mask.centres(ring)).query(mask.xy, workers=_workers(mask.keys.size))[0]
        - 0.5 * mask.h
    )


@numba.njit(cache=True, nogil=True)
def _neighbour_table(keys: np.ndarray, width: int) -> np.ndarray:  # pragma: no cover - compiled
    """(m, 8) index of each open pixel's 8 neighbours among the sorted unique ``keys``, -1
    where closed. Columns: the neighbours at key offsets -(w+1), -w, -(w-1), -1, 1, w-1, w,
    w+1 (w >= 3), so each row's neighbours come in ascending order. Each forward offset is one
    walk of two pointers along the keys."""
    m = keys.size
    nb = np.full((m, 8), -1, dtype=np.int64)
    offsets = np.array([1, width - 1, width, width + 1], dtype=np.int64)
    for k in range(4):
        j = 0
        for i in range(m):
            target = keys[i] + offsets[k]
            while j < m and keys[j] < target:
                j += 1
            if j == m:
                break
            if keys[j] == target:
                nb[i, 4 + k] = j
                nb[j, 3 - k] = i
    return nb


@numba.njit(cache=True, nogil=True)
def _table_csr(nb: np.ndarray, lengths: np.ndarray):  # pragma: no cover - compiled
    """CSR arrays (indptr, indices, data) of the neighbour table ``nb``, an edge of length
    ``lengths[col]`` for each entry >= 0, in the table's (ascending) order."""
    m = nb.shape[0]
    indptr = np.zeros(m + 1, dtype=np.int64)
    for i in range(m):
        indptr[i + 1] = indptr[i] + (nb[i] >= 0).sum()
    indices = np.empty(indptr[m], dtype=np.int64)
    data = np.empty(indptr[m], dtype=np.float64)
    for i in range(m):
        e = indptr[i]
        for col in range(8):
            if nb[i, col] >= 0:
                indices[e], data[e] = nb[i, col], lengths[col]
                e += 1
    return indptr, indices, data


def _pixel_graph(mask: _Mask, nb: np.ndarray | None = None) -> csr_matrix:
    """8-neighbour graph of the open pixels, edges weighted by length, plus a bridge from every
    other component to the largest one (from the pixel nearest to it, the first of equals);
    symmetric (each edge stored both ways). ``nb``: the :func:`_neighbour_table`, if made."""
    m, h, width = mask.keys.size, mask.h, mask.width
    nb = _neighbour_table(mask.keys, width) if nb is None else nb
    diag = h * math.sqrt(2)
    indptr, indices, data = _table_csr(nb, np.array([diag, h, diag, h, h, diag, h, diag]))
    graph = csr_matrix((data, indices, indptr), shape=(m, m))
    n_comp, comp = connected_components(graph, directed=False)
    if n_comp == 1:
        return graph
    main = np.argmax(np.bincount(comp))
    in_main = np.flatnonzero(comp == main)
    # A component's pixel nearest to another lies on its edge (a pixel with a closed
    # 4-neighbour): from any other pixel one step towards the target comes nearer.
    others = np.flatnonzero((comp != main) & (nb[:, [1, 3, 4, 6]] < 0).any(axis=1))
    d_o, j_o = cKDTree(mask.xy[in_main]).query(mask.xy[others])
    by = np.lexsort((d_o, comp[others]))
    sel = by[np.r_[True, np.diff(comp[others][by]) != 0]]
    r, c, ln = others[sel], in_main[j_o[sel]], d_o[sel]
    return graph + csr_matrix((np.r_[ln, ln], (np.r_[r, c], np.r_[c, r])), shape=(m, m))


@numba.njit(cache=True, nogil=True)
def _lower(
    indptr: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    sources: np.ndarray,
    dist: np.ndarray,
    pred: np.ndarray,
) -> None:
    """Dijkstra from ``sources`` over a symmetric CSR graph, in place: every node that lies
    nearer to one of them than its ``dist`` gets that distance and its predecessor (-1 at a
    source). With ``dist`` the distances to earlier sources, this adds sources to a
    multi-source Dijkstra, visiting only the nodes that come nearer; ties keep the old.

    The queue is a binary heap of nodes keyed by ``dist`` with decrease-key (``slot``: a
    node's place in it, -1 never queued, -2 settled); each entry carries its key (``key``),
    so that sifting compares keys in the heap, not in ``dist`` at its nodes."""
    heap = np.empty(dist.shape[0], dtype=np.int64)
    key = np.empty(dist.shape[0], dtype=np.float64)
    slot = np.full(dist.shape[0], -1, dtype=np.int64)
    size = 0
    for s in sources:
        if dist[s] > 0.0:  # all keys 0: any order is a heap
            dist[s], pred[s] = 0.0, -1
            heap[size], key[size], slot[s] = s, 0.0, size
            size += 1
    while size > 0:
        u, du = heap[0], key[0]
        slot[u] = -2
        size -= 1
        if size > 0:  # the last node sifts down from the top
            x, kx, i = heap[size], key[size], 0
            while 2 * i + 1 < size:
                c = 2 * i + 1
                if c + 1 < size and key[c + 1] < key[c]:
                    c += 1
                if key[c] >= kx:
                    break
                heap[i], key[i] = heap[c], key[c]
                slot[heap[i]] = i
                i = c
            heap[i], key[i], slot[x] = x, kx, i
        for k in range(indptr[u], indptr[u + 1]):
            v, nd = indices[k], du + weights[k]
            if nd >= dist[v] or slot[v] == -2:
                continue
            dist[v], pred[v] = nd, u
            i = slot[v]
            if i == -1:
                i = size
                size += 1
            while i > 0 and key[(i - 1) // 2] > nd:  # sift up
                heap[i], key[i] = heap[(i - 1) // 2], key[(i - 1) // 2]
                slot[heap[i]] = i
                i = (i - 1) // 2
            heap[i], key[i], slot[v] = v, nd, i


class _Sweep:
    """Distances from a growing set of source nodes (and each node's predecessor towards
    them) over a symmetric graph (:func:`_lower`)."""

    def __init__(self, graph: csr_matrix):
        self._csr = (graph.indptr, graph.indices, np.asarray(graph.data, dtype=np.float64))
        self.dist = np.full(graph.shape[0], np.inf)
        self.pred = np.full(graph.shape[0], -1, dtype=np.int64)

    def add(self, sources) -> _Sweep:
        _lower(*self._csr, np.asarray(sources, dtype=np.int64).reshape(-1), self.dist, self.pred)
        return self

    def restart(self, sources) -> _Sweep:
        self.dist[:] = np.inf
        self.pred[:] = -1
        return self.add(sources)


def _mid_path(graph: csr_matrix, cost: csr_matrix) -> np.ndarray:
    """Pixels of the cheapest path by ``cost`` between the ends of the geodesic diameter of
    ``graph`` (two Dijkstra sweeps)."""
    sweep = _Sweep(graph)
    a = int(np.argmax(sweep.add(0).dist))
    b = int(np.argmax(sweep.restart(a).dist))
    pred = _Sweep(cost).add(a).pred
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1])


class Skeleton(NamedTuple):
    """A crack's skeleton (module docstring), in the shifted coordinates of its ``mask``.

    Attributes:
        mask: The open pixels.
        dist: Each open pixel's distance to the mask edge (D).
        tree: The crack's (deduplicated, shifted) projected points.
        delta: δ, the larger of the projections' and the points' own spacing.
        cell: The projections' median nearest-neighbour distance.
        paths: Pixel indices of the main trace, then of each branch, which starts at the
            pixel where it joins.
        attach: For each branch, the path it joins and the position on that path.
    """

    mask: _Mask
    dist: np.ndarray
    tree: cKDTree
    delta: float
    cell: float
    paths: list[np.ndarray]
    attach: list[tuple[int, int]]


def _branches(
    graph: csr_matrix, cost: csr_matrix, dist: np.ndarray, main: np.ndarray, delta: float
):
    """Branch paths (each from the pixel where it joins) and where each joins (module
    docstring). The distances to the skeleton are kept and lowered as branches join it."""
    paths, attach = [main], []
    on = np.full(graph.shape[0], -1, dtype=np.int64)  # path of each skeleton pixel
    pos = np.zeros(graph.shape[0], dtype=np.int64)
    on[main], pos[main] = 0, np.arange(main.size)
    along, cheap = _Sweep(graph).add(main), _Sweep(cost).add(main)
    for _ in range(MAX_BRANCHES):
        far = np.where(np.isfinite(along.dist), along.dist, -1.0)
        tip = int(np.argmax(far))
        path = [tip]
        while on[path[-1]] < 0 and cheap.pred[path[-1]] >= 0:
            path.append(int(cheap.pred[path[-1]]))
        join = path[-1]
        if on[join] < 0 or far[tip] - dist[join] < max(BRANCH_MIN, 2 * dist[join] + delta):
            break
        branch = np.array(path[::-1])
        attach.append((int(on[join]), int(pos[join])))
        on[branch[1:]], pos[branch[1:]] = len(paths), np.arange(1, branch.size)
        paths.append(branch)
        along.add(branch[1:])
        cheap.add(branch[1:])
    return paths, attach


def skeleton_2d(q: np.ndarray, spacing: float = 0.0, branches: bool = True) -> Skeleton | None:
    """The skeleton of projected crack points ``q`` (n, 2) (module docstring); ``spacing``:
    the points' own spacing in 3D (0: unknown); ``branches``: look for branches. None for
    fewer than two distinct points."""
    q = _dedupe(q)
    n = q.shape[0]
    if n < 2:
        return None
    nn = cKDTree(q).query(q, k=2)[0][:, 1]
    cell = float(np.median(nn))  # what one point stands for across the crack, seen from above
    delta = max(cell, spacing)
    h = min(delta, 0.5 * delta * math.sqrt(max(1.0, 4.0 * n / MAX_PIXELS)))
    mask, tree = _open_mask(q, h, delta)
    nb = _neighbour_table(mask.keys, mask.width)
    dist = _edge_distance(mask, nb)
    graph = _pixel_graph(mask, nb)
    cost = graph.copy()
    ends = np.repeat(np.arange(graph.shape[0]), np.diff(graph.indptr))
    cost.data = graph.data / (0.5 * (dist[ends] + dist[graph.indices])) ** 2
    main = _mid_path(graph, cost)
    paths, attach = [main], []
    if branches:
        paths, attach = _branches(graph, cost, dist, main, delta)
    return Skeleton(mask, dist, tree, delta, cell, paths, attach)


def pca_axes(pts: np.ndarray) -> np.ndarray:
    """Principal axes of (n, d) points as columns, largest variance first."""
    centred = pts - pts.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    return vecs[:, ::-1]


def _arc(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def _junctions(sk: Skeleton) -> tuple[list[list[int]], np.ndarray, np.ndarray]:
    """Per path the positions it is cut at (its ends and where branches join it), and per
    junction (one per branch) its node (junctions closer than max(2 D, 2 δ) are one) and
    centre."""
    cuts = [[0, p.size - 1] for p in sk.paths]
    points = []
    for parent, at in sk.attach:
        cuts[parent].append(at)
        points.append(sk.mask.xy[sk.paths[parent][at]])
    cuts = [sorted(set(c)) for c in cuts]
    if not points:
        return cuts, np.zeros(0, np.int64), np.zeros((0, 2))
    points = np.array(points)
    reach = np.array([max(2 * sk.dist[sk.paths[p][a]], 2 * sk.delta) for p, a in sk.attach])
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    close = csr_matrix(d <= np.maximum(reach[:, None], reach[None]))
    node = connected_components(close, directed=False)[1]
    centre = np.array([points[node == j].mean(axis=0) for j in range(node.max() + 1)])
    return cuts, node, centre


def _arms(sk: Skeleton) -> tuple[list[np.ndarray], dict[int, list]]:
    """The skeleton cut at its junctions: each arm's pixels, and per junction node the arms
    that end there with their directions away from it."""
    cuts, node, centre = _junctions(sk)
    xy = sk.mask.xy
    arms, ends = [], {}
    node_at = {}
    for k, (parent, at) in enumerate(sk.attach):
        node_at[(parent, at)] = node[k]
        node_at[(k + 1, 0)] = node[k]
    for k, c in enumerate(cuts):
        for a, b in zip(c[:-1], c[1:], strict=True):
            pix = sk.paths[k][a : b + 1]
            arm = len(arms)
            arms.append(pix)
            s = _arc(xy[pix])
            reach = min(DIRECTION_REACH, s[-1])
            for at, far in ((a, np.searchsorted(s, reach)), (b, np.searchsorted(s, s[-1] - reach))):
                j = node_at.get((k, at))
                if j is not None:
                    v = xy[pix[far]] - centre[j]
                    ends.setdefault(j, []).append((arm, v / max(float(np.linalg.norm(v)), 1e-12)))
    return arms, ends


def crack_groups(sk: Skeleton, angle: float) -> list[tuple[np.ndarray, int]]:
    """Pixels of the skeleton and the crack group of each, 0..G-1 (module docstring): traces
    continuing to within ``angle`` degrees through a junction are one, crossing traces apart,
    unpaired arms with the longest trace they meet. Returns (pixel indices, group) per arm."""
    arms, ends = _arms(sk)
    xy = sk.mask.xy
    length = np.array([_arc(xy[p])[-1] for p in arms])
    parent = np.arange(len(arms))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    def union(i: int, j: int) -> None:
        ri, rj = root(i), root(j)
        parent[max(ri, rj)] = min(ri, rj)

    cos = math.cos(math.radians(angle))
    paired = {}
    for j, incident in ends.items():
        # Arms with both ends here (between junctions that are one) and short arms are no
        # traces of their own: they pair with none.
        here = [a for a, _ in incident]
        free = [(a, u) for a, u in incident if here.count(a) == 1 and length[a] >= BRANCH_MIN]
        pairs = sorted(
            ((-float(u @ v), a, b, u) for (a, u), (b, v) in itertools.combinations(free, 2)),
            key=lambda t: t[:3],
            reverse=True,
        )
        taken, axes = set(), []
        for c, a, b, u in pairs:
            if c >= cos and a not in taken and b not in taken:
                taken |= {a, b}
                union(a, b)
                axes.append((a, u))
        # Two traces through one junction that run side by side are one (a wide crack's two
        # edges): only traces crossing at more than the angle stay apart.
        for (a, u), (b, v) in itertools.combinations(axes, 2):
            if abs(float(u @ v)) >= cos:
                union(a, b)
        paired[j] = taken
    for j, incident in ends.items():
        arms_here = sorted({a for a, _ in incident})
        if not paired[j]:
            for a in arms_here[1:]:
                union(arms_here[0], a)
    # Unpaired arms join the longest trace they meet (trace length: its arms' total).
    total = np.zeros(len(arms))
    for i in range(len(arms)):
        total[root(i)] += length[i]
    for j, incident in ends.items():
        if not paired[j]:
            continue
        best = max(paired[j], key=lambda a: (total[root(a)], -root(a)))
        for a, _ in incident:
            if a not in paired[j]:
                union(best, a)
    roots = np.array([root(i) for i in range(len(arms))])
    group = np.unique(roots, return_inverse=True)[1].ravel()
    return [(pix, int(g)) for pix, g in zip(arms, group, strict=True)]

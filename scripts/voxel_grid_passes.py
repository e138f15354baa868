"""An experiment, not part of the package: the CLI with the network run over every tile several
times, each time with Algorithm 1's voxel grid shifted inside the tile, and the per-point
probabilities averaged over the passes (as over overlapping tiles).

    python scripts/voxel_grid_passes.py [--passes K] [--shift METRES] CLI-ARGUMENTS...

Pass j (0 .. K-1) shifts the grid by j / K * METRES along each axis (default 2 passes, 0.012 m:
about one cell of a 0.5 m tile brought to 2048 points, so the second pass is half a cell off).
The tiles themselves are unchanged. Every command that runs the network (detect, calibrate)
sees the averaged probabilities; a model's point refiner scores the mean once, as calibrate
fitted it on the mean. E.g.

    python scripts/voxel_grid_passes.py calibrate runs/default_model/cal_1*.ply \
        --model pointcrack3d/data/default_model.safetensors --tile-points 2048 -o FILE

Measured and not kept (README, "The default model"), with the twelve-scan network that was then
the shipped model: two passes found 667 of the 720 cracks of the three test sets against 673 for
one, more precisely, for twice the network time.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

import pointcrack3d.predict as predict
import pointcrack3d.tiling as tiling
from pointcrack3d.cli import main
from pointcrack3d.refine import refine_probs
from pointcrack3d.tiling import CloudFeatures

_voxel_batch = tiling._voxel_batch
_predict_cloud = predict.predict_cloud
_shift = np.zeros(3)


def _shifted_voxel_batch(q, flat, starts, origins, size, n, seeds, samples, owners, n_real):
    # The points are taken relative to origin - shift: the grid moves by -shift, the tile not.
    _voxel_batch(q, flat, starts, origins - _shift, size, n, seeds, samples, owners, n_real)


def _passes_predict(passes: int, metres: float):
    def predict_cloud(cloud, bundle, *, refine=True, **kwargs):
        global _shift
        total = np.zeros(len(cloud), np.float64)
        try:
            for j in range(passes):
                _shift = np.full(3, j / passes * metres)
                total += _predict_cloud(cloud, bundle, refine=False, **kwargs)
        finally:
            _shift = np.zeros(3)
        probs = (total / passes).astype(np.float32)
        if refine and bundle.refiner is not None:  # once, on the mean, as calibrate fits it
            feats = CloudFeatures(cloud, bundle.features, bundle.tile.descriptor_spacing)
            probs = refine_probs(cloud.xyz, probs, feats, bundle.refiner)
        return probs

    return predict_cloud


if __name__ == "__main__":
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--shift", type=float, default=0.012)
    known, rest = parser.parse_known_args()
    if known.passes < 1:
        sys.exit("--passes must be >= 1")
    tiling._voxel_batch = _shifted_voxel_batch
    predict.predict_cloud = _passes_predict(known.passes, known.shift)
    sys.exit(main(rest))

"""Render docs/synthetic_{tiny,train,benchmark}.png: python docs/render.py [--skip-benchmark]."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from pointcrack3d.synth import make_scene, render_scene

if __name__ == "__main__":
    here = Path(__file__).parent
    presets = ["tiny", "train"] + ([] if "--skip-benchmark" in sys.argv else ["benchmark"])
    for preset in presets:
        t = time.perf_counter()
        scene = make_scene(preset, seed=1)
        made = time.perf_counter() - t
        render_scene(scene, here / f"synthetic_{preset}.png", max_points=2_500_000)
        n = len(scene.cloud)
        print(f"{preset}: {n} points, {len(scene.cracks)} cracks, made in {made:.1f} s")
        del scene

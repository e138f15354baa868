"""The simulator: labelled laser scans of cracked rock (cliffs and tunnels).

:func:`make_scene` builds a scene from a preset ("tiny", "train", "benchmark") and a seed;
``surface`` carves the rock's height fields and cracks, ``scanner`` casts the scanner's rays,
``recipes`` holds the presets, ``render`` draws a scene.
"""

from pointcrack3d.synth.recipes import DEFAULT_SURVEY_OFFSET, KINDS, OVERRIDES, PRESETS
from pointcrack3d.synth.render import panorama, render_scene
from pointcrack3d.synth.scene import (
    CrackTruth,
    Scene,
    make_scene,
    scene_from_config,
    write_crack_truth,
)

__all__ = [
    "DEFAULT_SURVEY_OFFSET",
    "KINDS",
    "OVERRIDES",
    "PRESETS",
    "CrackTruth",
    "Scene",
    "make_scene",
    "panorama",
    "render_scene",
    "scene_from_config",
    "write_crack_truth",
]

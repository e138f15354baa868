"""The public Python API: the names it exports, and the README's example run as written."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pointcrack3d as pc

README = Path(__file__).parent.parent / "README.md"


def test_every_public_name_resolves():
    for name in pc.__all__:
        assert getattr(pc, name) is not None, name
    for verb in ("read_cloud", "write_cloud", "load_model", "detect_cloud", "train_model",
                 "calibrate_model", "evaluate_clouds", "make_scene"):  # fmt: skip
        assert callable(getattr(pc, verb)) and getattr(pc, verb).__doc__, verb


def test_readme_python_example_runs(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 1
    here = os.getcwd()
    os.chdir(tmp_path)
    try:
        exec(compile(blocks[0], "README.md", "exec"), {})
    finally:
        os.chdir(here)
    labelled = pc.read_cloud(tmp_path / "scan.cracks.ply")
    assert {"crack_prob", "crack_id"} <= set(labelled.fields)
    assert len(labelled) == len(pc.make_scene("tiny", seed=0).cloud)

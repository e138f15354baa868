"""Running a benchmark's measured part in a fresh Python process (its peak memory its own)."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def run_child(code: str, *args: str, package_root: str | None = None) -> dict:
    """Run ``code`` with ``args`` in a new interpreter; the JSON object it prints last.
    ``package_root``: a checkout whose ``pointcrack3d`` the child imports instead of this
    one (the child then runs in it, since ``-c`` puts the working folder first on the path:
    give it absolute paths). A failed run ends the benchmark with its error output."""
    env = dict(os.environ)
    if package_root is not None:
        env["PYTHONPATH"] = os.pathsep.join([package_root, env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env,
        cwd=package_root,
    )  # fmt: skip
    if proc.returncode != 0:
        sys.exit(f"run {args} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])

"""Running a benchmark's measured part in a fresh Python process (its peak memory its own)."""

from __future__ import annotations

import json
import subprocess
import sys


def run_child(code: str, *args: str) -> dict:
    """Run ``code`` with ``args`` in a new interpreter; the JSON object it prints last.
    A failed run ends the benchmark with its error output."""
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"run {args} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])

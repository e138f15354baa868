"""Write configs/default.yaml from the configuration dataclasses.

python scripts/default_config.py
"""

from pathlib import Path

from pointcrack3d.config import default_yaml

if __name__ == "__main__":
    path = Path(__file__).parent.parent / "configs" / "default.yaml"
    path.write_text(default_yaml())
    print(f"wrote {path}")

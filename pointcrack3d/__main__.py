"""``python -m pointcrack3d``: the command line."""

import sys

from pointcrack3d.cli import main

sys.exit(main())

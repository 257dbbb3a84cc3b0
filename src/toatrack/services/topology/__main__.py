"""`python -m toatrack.services.topology [--secure]`: print compose.yaml (or its override)."""

import sys

from .compose import main

sys.exit(main())

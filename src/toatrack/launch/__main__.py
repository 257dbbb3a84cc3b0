"""`python -m toatrack.launch` = `toatrack launch`."""

import sys

from .cli import main

sys.exit(main())

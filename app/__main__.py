"""``python -m app serve --host H --port P``."""

import sys

from .cli import main

sys.exit(main())

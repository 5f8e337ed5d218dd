"""``python -m benchmarks [--json] [--only NAME] [--repeat K]``."""

import sys

from .run import main

sys.exit(main())

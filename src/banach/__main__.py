"""``python -m banach``: the same as the ``banach`` command."""

from .cli import main

raise SystemExit(main())

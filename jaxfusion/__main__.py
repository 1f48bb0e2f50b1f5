"""``python -m jaxfusion``: the command-line interface (see :mod:`jaxfusion.cli`)."""

from .cli import main

raise SystemExit(main())

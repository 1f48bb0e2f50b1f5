"""``python -m jaxfusion``: the command-line interface (see :mod:`jaxfusion.cli`)."""

from jaxfusion.cli import main

raise SystemExit(main())

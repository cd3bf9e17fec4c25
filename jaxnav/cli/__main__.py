"""``python -m jaxnav.cli``."""

from jaxnav.cli import main

raise SystemExit(main())

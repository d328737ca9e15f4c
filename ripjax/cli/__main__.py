"""``python -m ripjax.cli``."""

from . import main

raise SystemExit(main())

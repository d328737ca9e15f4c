from . import main

raise SystemExit(main())  # python -m ripjax.cli

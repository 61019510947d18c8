"""``python -m service``: the same as the ``harvestd`` console script."""

from service.cli import main

raise SystemExit(main())

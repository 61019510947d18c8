"""``python -m service``: the same as the ``harvestd`` console script."""

from service.cli import console_main

console_main()

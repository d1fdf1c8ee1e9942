"""`python -m tdcr_cli <command> ...`: the `tdcr` console command without installing it."""

import sys

from tdcr_cli.main import main

sys.exit(main())

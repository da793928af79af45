"""`python -m ground_station.cli`: the `mlcs` command without the installed script."""

import sys

from ground_station.cli import main

sys.exit(main())

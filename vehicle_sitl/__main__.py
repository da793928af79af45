"""`python -m vehicle_sitl` is `mlcs sitl`."""

import sys

from vehicle_sitl.cli import main

sys.exit(main())

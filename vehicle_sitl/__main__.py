"""`python -m vehicle_sitl` is `mlcs sitl`."""

import sys

from .cli import main

sys.exit(main())

"""`python -m sim_target --config FILE`: the same as the `sim-target` command."""

import sys

from sim_target.cli import main

sys.exit(main())

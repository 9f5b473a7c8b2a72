"""`python -m hil` is the `hil` command."""

import os
import sys

if os.environ.get("HIL_PARENT_PID"):
    # Started as a child of a hil process (the demo's dashboard): end with it, through the
    # command's own SIGTERM handling (hil.procs; the dashboard closes its recording).
    from hil.procs import watch_parent

    watch_parent()

# after the watchdog: an orphan stops even while it imports
from hil.cli import main

sys.exit(main())

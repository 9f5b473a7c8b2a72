"""`hil` subcommands, one module each.

A module here defines `NAME`, `HELP`, `add_arguments(parser)` and `run(args) -> int`.
Heavy imports (CAN, Zenoh, Rerun, matplotlib) go inside `run`, so `hil --help` stays fast
and the core stays importable without them.
"""

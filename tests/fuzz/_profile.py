"""The fuzz suite's hypothesis settings: derandomized (the same examples on every run, so CI is
reproducible and a failure found once is found again), no example database, no deadline
(a shared 2-core VM), budgets sized so the whole suite stays under a minute. Applied per test
with `@FUZZ` (never as a global profile, so other suites keep their own settings). Set
FUZZ_EXAMPLES=N to run N times more examples (a deeper local search, randomized)."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

_SCALE = int(os.environ.get("FUZZ_EXAMPLES", "1"))


def fuzz(max_examples: int) -> settings:
    return settings(
        max_examples=max_examples * _SCALE,
        derandomize=_SCALE == 1,
        database=None,
        deadline=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.function_scoped_fixture,
            HealthCheck.data_too_large,
        ],
        print_blob=True,
    )

import itertools
import os

import pytest

_ids = itertools.count()


@pytest.fixture
def vchannel():
    """A python-can virtual channel name of this test only (the registry is process-global)."""
    return f"test-{os.getpid()}-{next(_ids)}"

"""python-can without its .mf4 dependency until a .mf4 log is opened.

`import can` imports `can.io.mf4`, which imports asammdf when it is installed (it is: a
declared dependency, for .mf4 CAN logs), and asammdf imports pandas, canmatrix and numexpr.
`python benchmarks/bench_startup.py --runs 7` on this host: `import can` 884 ms over the bare
interpreter, 156 ms with the deferral (5.7x); paid by every process of a run (master,
sim-target) and by each of the suite's subprocesses. In the software-emulated vcan guest
(scripts/vcan-vm.sh) asammdf was 29 s of the 37 s python-can took to import.

`defer_mf4()` runs when `drivers`, `hil.rig` or `sim_target` is first imported. It puts a finder
in front of the import system that changes one thing: while python-can's can.io.mf4 module
runs, `import asammdf` fails, so the module takes its own "asammdf not installed" branch; its
MF4Writer and MF4Reader are then given an `__init__` that first imports asammdf and runs the
module again (`enable_mf4`). The classes python-can already handed out (can.MF4Writer, the
Logger's and LogReader's tables) look their names up in that module's namespace and find
asammdf there. So a .mf4 log is written and read as before, by our code or anyone's, and the
other formats never pay for it. Any other `import asammdf` is untouched.
"""

from __future__ import annotations

import functools
import importlib
import importlib.abc
import importlib.machinery
import sys
from typing import Any

_DEFERRED = "asammdf"
_MODULE = "can.io.mf4"
_CLASSES = ("MF4Writer", "MF4Reader")


class _DeferMF4(importlib.abc.MetaPathFinder):
    enabled = False  # asammdf imported for python-can: nothing deferred any more
    running = False  # can.io.mf4 is being executed by _Loader

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if _DeferMF4.enabled:
            return None
        if name == _DEFERRED and _DeferMF4.running:
            # python-can's `try: import asammdf ... except ImportError: asammdf = None`
            raise ImportError(f"{_DEFERRED}: deferred by drivers.pycan until a .mf4 log is opened")
        if name == _MODULE:
            spec = importlib.machinery.PathFinder.find_spec(name, path)
            if spec is not None and spec.loader is not None:
                spec.loader = _Loader(spec.loader)
            return spec
        return None


class _Loader(importlib.abc.Loader):
    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def create_module(self, spec: Any) -> Any:
        return self.inner.create_module(spec)

    def exec_module(self, module: Any) -> None:
        _DeferMF4.running = not _DeferMF4.enabled
        try:
            self.inner.exec_module(module)
        finally:
            _DeferMF4.running = False
        if getattr(module, "asammdf", 0) is None and not _DeferMF4.enabled:
            for name in _CLASSES:
                cls = getattr(module, name, None)
                if isinstance(cls, type):
                    cls.__init__ = _enabling(cls.__init__)

    def __getattr__(self, name: str) -> Any:  # get_source, get_code, ... of the real loader
        return getattr(self.inner, name)


def _enabling(init: Any) -> Any:
    @functools.wraps(init)
    def init_with_asammdf(self: Any, *args: Any, **kwargs: Any) -> None:
        enable_mf4()
        init(self, *args, **kwargs)

    return init_with_asammdf


def defer_mf4() -> None:
    """Install the finder once (idempotent; no effect on a python-can imported already)."""
    if not any(isinstance(f, _DeferMF4) for f in sys.meta_path):
        sys.meta_path.insert(0, _DeferMF4())


def enable_mf4() -> None:
    """Import asammdf for python-can's .mf4 writer and reader now. Raises ImportError when it
    is not installed (python-can's own classes then say so: NotImplementedError)."""
    _DeferMF4.enabled = True
    mf4 = sys.modules.get(_MODULE)
    if mf4 is None or mf4.asammdf is not None:
        return  # not imported yet (it will find asammdf), or it has it
    try:
        importlib.import_module(_DEFERRED)
    except ImportError:
        return
    importlib.reload(mf4)

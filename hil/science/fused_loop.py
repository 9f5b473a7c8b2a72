"""The direct closed loop's fused kernel (`hil.science.sim`), one per control law.

This file is a template as well as a module. The loop calls the law's compiled form
(`hil.control.laws.Kernels`) as the module globals `law_reset` and `law_step`, imported on the
line marked LAW-IMPORT. `kernel_for(kernels)` writes a copy of this file with that line naming
the law's own kernels into a cache folder and imports it: numba then caches the loop compiled
for that law like any other function (its cache follows a file and the functions it calls
as globals; a dispatcher passed as an argument is a new type in every process and never hits
the cache: about 3 s of compilation per process and law). The copy's name holds a hash of this
file, the law's module and the plant's and model's sources, so a change to any of them
compiles a new one instead of reusing a stale kernel.

A law whose kernels cannot be imported by name (defined in __main__ or inside a function)
gets a copy in a temporary folder with its kernels set as globals: compiled once per process.
As imported here, the globals are `hil.science._null_law`'s (zero torque), which keeps this
file a valid module that the tests and the linters read as any other.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numba import njit

from hil.robot import model
from hil.robot.model import integrate_kernel
from hil.robot.plant import measure_kernel, saturate_kernel
from hil.science._null_law import null_reset as law_reset  # LAW-IMPORT reset
from hil.science._null_law import null_step as law_step  # LAW-IMPORT step

__all__ = ["kernel_for", "loop_kernel", "wire_torque"]


@njit(cache=True)
def wire_torque(tau_cmd, limit, quantum, out):
    """Master-side limits and wire format: clip to +-limit, then round to the quantum
    (round half to even, as Python's round() in drivers.units)."""
    for i in range(3):
        t = min(max(tau_cmd[i], -limit), limit)
        if quantum > 0.0:
            t = np.rint(t / quantum) * quantum
        out[i] = t


@njit(cache=True)
def loop_kernel(
    p_ctrl, state, tau, dbuf,  # the law's compiled form's parameters, state and outputs
    q_d, qd_d, qdd_d, dt,
    p_plant, q, qd, tau_applied, friction, lag_s, tau_actual, h, n_sub,  # the plant's own buffers
    q_min, q_max, min_parallel, max_speed, work, plant_limit,
    counts_per_rad, vres, pos_std, vel_std, noise, noise_stride, pos_counts, vel_counts,
    limit, quantum, delay,
    q_m, qd_m, tau_cmd, tau_sent, diag,
):  # fmt: skip
    """The whole closed loop of `simulate` in one compiled call, the same steps in the same
    order as its Python loop (so bit-identical records): measure, control, wire, integrate.
    `law_reset` and `law_step` are the law's njit functions, globals of this module (see the
    module docstring).
    Returns (cycles completed, status): status model.ST_OK, or -1 for a non-finite torque, or
    the integrator's status of the failing cycle."""
    n = q_d.shape[0]
    zero = np.zeros(3)
    for k in range(n):
        measure_kernel(
            q, qd, counts_per_rad, vres, pos_std, vel_std, noise, noise_stride * k,
            pos_counts, vel_counts, q_m[k], qd_m[k],
        )  # fmt: skip
        if k == 0:
            law_reset(p_ctrl, state, 0.0, q_d[0], qd_d[0], qdd_d[0], q_m[0], qd_m[0])
        law_step(p_ctrl, state, k * dt, q_d[k], qd_d[k], qdd_d[k], q_m[k], qd_m[k], dt, tau, dbuf)
        tau_cmd[k] = tau
        diag[k] = dbuf
        wire_torque(tau, limit, quantum, tau_sent[k])
        # [t_k, t_k+1) under the torque latched at SYNC k: the one sent in cycle k-1-delay
        j = k - 1 - delay
        hold = tau_sent[j] if j >= 0 else zero
        if saturate_kernel(hold, plant_limit, tau_applied) < 0:
            return k, -1
        st = integrate_kernel(
            p_plant, q, qd, tau_applied, friction, lag_s, tau_actual, h, n_sub,
            q_min, q_max, min_parallel, max_speed, work,
        )  # fmt: skip
        if st != model.ST_OK:
            return k, st
    return n, model.ST_OK


_MARK = "from hil.science._null_law import "  # the LAW-IMPORT lines
_LOCK = threading.Lock()
_LOADED: dict[tuple[int, int], Any] = {}
_TMP: list[tempfile.TemporaryDirectory] = []


def _cache_dir() -> Path | None:
    """Where the per-law copies go: beside numba's cache if NUMBA_CACHE_DIR is set, else the
    user's cache folder; None if neither can be written."""
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "delta-hil"
    )
    d = Path(base) / "fused"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return d if os.access(d, os.W_OK) else None


def _importable(fn: Any) -> tuple[str, str] | None:
    py = getattr(fn, "py_func", fn)
    mod, name = py.__module__, py.__name__
    if mod == "__main__" or "<locals>" in py.__qualname__:
        return None
    m = sys.modules.get(mod)
    if m is None or getattr(m, name, None) is not fn:
        return None
    return mod, name


def _source(obj: Any) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def kernel_for(kernels: Any) -> Any:
    """The fused loop kernel compiled for a law's `Kernels` (cached across processes when its
    kernels can be imported by name)."""
    key = (id(kernels.reset), id(kernels.step))
    with _LOCK:
        got = _LOADED.get(key)
        if got is not None:
            return got
        here = Path(__file__)
        template = here.read_text()
        named = (_importable(kernels.reset), _importable(kernels.step))
        folder = _cache_dir() if None not in named else None
        if folder is not None:
            (mr, nr), (ms, ns) = named
            new = {
                "reset": f"from {mr} import {nr} as law_reset",
                "step": f"from {ms} import {ns} as law_step",
            }
        else:  # set by kernel_for before the first call
            new = {"reset": "law_reset = None", "step": "law_step = None"}
        lines = [new[ln.rsplit(" ", 1)[1]] if ln.startswith(_MARK) else ln for ln in template.splitlines()]
        text = "\n".join(lines) + "\n"
        law_module = sys.modules.get(getattr(kernels.step, "__module__", ""))
        parts = [text, numba.__version__, _source(law_module)]
        parts += [_source(sys.modules[m]) for m in ("hil.robot.model", "hil.robot.plant")]
        digest = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:20]
        if folder is None:
            tmp = tempfile.TemporaryDirectory(prefix="hil-fused-")
            _TMP.append(tmp)  # removed at exit
            folder = Path(tmp.name)
        name = f"hil_fused_{digest}"
        path = folder / f"{name}.py"
        if not path.exists():
            tmp_path = path.with_suffix(f".{os.getpid()}.tmp")
            tmp_path.write_text(text)
            os.replace(tmp_path, path)  # atomic: two processes may write the same copy
        # A stable module name in sys.modules: numba's cached kernel finds its globals by it.
        mod = sys.modules.get(name)
        if mod is None:
            spec = importlib.util.spec_from_file_location(name, path)
            if spec is None or spec.loader is None:  # pragma: no cover - a file we just wrote
                raise ImportError(f"cannot import the fused loop {path}")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[name] = mod
            spec.loader.exec_module(mod)
        if None in named:
            mod.law_reset, mod.law_step = kernels.reset, kernels.step
        _LOADED[key] = mod.loop_kernel
        return mod.loop_kernel

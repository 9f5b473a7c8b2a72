"""hil.control.rt: what configure_realtime applies, how refusals are reported, and restore.

Steps that change the scheduler or lock memory run in a child process, so the test runner
itself never becomes a SCHED_FIFO process.
"""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil.config import ConfigError, load_section
from hil.control.rt import RtOptions, configure_realtime, gc_paused, get_timer_slack_ns

ROOT = Path(__file__).resolve().parents[2]

# The child prints the state before, the report, and the state after restore().
_PROBE = textwrap.dedent(
    """
    import json, os, sys
    sys.path.insert(0, {root!r})
    from hil.control.rt import configure_realtime, get_timer_slack_ns, vm_locked_kb
    {prelude}
    def state():
        return {{"policy": os.sched_getscheduler(0), "prio": os.sched_getparam(0).sched_priority,
                 "cpus": sorted(os.sched_getaffinity(0)), "locked_kb": vm_locked_kb(),
                 "slack": get_timer_slack_ns(), "switch": sys.getswitchinterval()}}
    before = state()
    rep = configure_realtime(**{kwargs})
    during = state()
    problems = rep.restore()
    after = state()
    print(json.dumps({{"before": before, "during": during, "after": after,
                       "report": rep.as_dict(), "restore_problems": problems}}))
    """
)


def _probe(kwargs: dict, prelude: str = "") -> dict:
    code = _PROBE.format(root=str(ROOT), prelude=prelude, kwargs=repr(kwargs))
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert res.returncode == 0, res.stderr  # refusals must never raise
    return json.loads(res.stdout.strip().splitlines()[-1])


def _can_rt() -> bool:
    try:
        import resource

        return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 80
    except (ImportError, OSError):
        return False


def test_every_step_is_applied_or_reported():
    out = _probe({"priority": 80, "cpu": 0, "lock_memory": True, "timer_slack_ns": 1,
                  "switch_interval_s": 2e-4})  # fmt: skip
    rep = out["report"]
    steps = ("SCHED_FIFO", "CPU affinity", "mlockall", "timer slack", "switch interval")
    for step in steps:
        applied = any(a.startswith(step) for a in rep["applied"])
        refused = any(w.startswith(step) and "refused" in w for w in rep["warnings"])
        assert applied != refused, (step, rep)
    assert rep["switch_interval_s"] == pytest.approx(2e-4)
    assert out["during"]["switch"] == pytest.approx(2e-4)


@pytest.mark.skipif(not _can_rt(), reason="needs root or RLIMIT_RTPRIO >= 80 for SCHED_FIFO")
def test_report_and_restore_with_privileges():
    out = _probe({"priority": 80, "cpu": 0, "lock_memory": True, "timer_slack_ns": 1,
                  "switch_interval_s": 1e-4})  # fmt: skip
    rep, before, during, after = out["report"], out["before"], out["during"], out["after"]
    assert rep["warnings"] == []
    assert rep["policy"] == "SCHED_FIFO" and rep["priority"] == 80
    assert during["policy"] == os.SCHED_FIFO and during["prio"] == 80
    assert during["cpus"] == [0] and rep["cpus"] == [0]
    assert rep["memory_locked"] and during["locked_kb"] > 0
    assert during["switch"] == pytest.approx(1e-4)
    # restore: everything back as before
    assert out["restore_problems"] == []
    assert after == before
    assert after["locked_kb"] == 0 and after["policy"] == os.SCHED_OTHER


_UNPRIVILEGED = """
import os, resource
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
if os.geteuid() == 0:
    os.setgroups([])
    os.setgid(65534)
    os.setuid(65534)
"""


def test_refusals_are_warnings_naming_step_and_errno():
    bad_cpu = (os.cpu_count() or 1) + 64
    out = _probe({"priority": 80, "cpu": bad_cpu, "lock_memory": True, "timer_slack_ns": 1,
                  "switch_interval_s": 1e-4}, prelude=_UNPRIVILEGED)  # fmt: skip
    rep = out["report"]
    warnings = "\n".join(rep["warnings"])
    assert "SCHED_FIFO priority 80 refused: EPERM" in warnings
    assert f"CPU affinity {{{bad_cpu}}} refused: EINVAL" in warnings
    assert "mlockall(MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT) refused: EPERM" in warnings
    assert rep["policy"] == "SCHED_OTHER" and not rep["memory_locked"]
    # what is allowed was still applied, and restore undoes it
    assert "timer slack 1 ns" in rep["applied"]
    assert out["during"]["slack"] == 1
    assert out["after"] == out["before"]


def test_invalid_priority_is_a_warning_not_an_exception():
    # Only the scheduler step: nothing else of the test process changes.
    policy = os.sched_getscheduler(0)
    rep = configure_realtime(priority=500, lock_memory=False, timer_slack_ns=None,
                             switch_interval_s=None)  # fmt: skip
    assert len(rep.warnings) == 1 and "SCHED_FIFO priority 500 refused: EINVAL" in rep.warnings[0]
    assert not rep.ok and rep.applied == []
    assert os.sched_getscheduler(0) == policy
    assert rep.restore() == []


def test_timer_slack_and_switch_interval_restore_in_process():
    slack0, switch0 = get_timer_slack_ns(), sys.getswitchinterval()
    rep = configure_realtime(priority=None, lock_memory=False, timer_slack_ns=1000,
                             switch_interval_s=5e-4)  # fmt: skip
    try:
        assert rep.ok and get_timer_slack_ns() == 1000 == rep.timer_slack_ns
        assert sys.getswitchinterval() == pytest.approx(5e-4)
    finally:
        assert rep.restore() == []
    assert get_timer_slack_ns() == slack0 and sys.getswitchinterval() == switch0
    assert rep.restore() == []  # idempotent


def test_gc_paused_freezes_disables_and_restores():
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
    gc.disable()
    try:
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # was disabled before: stays disabled
    finally:
        gc.enable()


def test_gc_paused_restores_on_exception():
    with pytest.raises(RuntimeError), gc_paused():
        raise RuntimeError("loop failed")
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_realtime_context_restores_on_exception():
    code = textwrap.dedent(
        f"""
        import gc, json, os, sys
        sys.path.insert(0, {str(ROOT)!r})
        from hil.control.rt import RtOptions, realtime, vm_locked_kb
        before = (os.sched_getscheduler(0), sys.getswitchinterval(), gc.isenabled())
        try:
            with realtime(RtOptions(priority=10, switch_interval_s=3e-4)) as rep:
                inside = (os.sched_getscheduler(0), sys.getswitchinterval(), gc.isenabled())
                raise ValueError("boom")
        except ValueError:
            pass
        after = (os.sched_getscheduler(0), sys.getswitchinterval(), gc.isenabled())
        print(json.dumps({{"before": before, "inside": inside, "after": after,
                           "fifo": "SCHED_FIFO priority 10" in rep.applied,
                           "locked_kb": vm_locked_kb()}}))
        """
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=False)  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["inside"][1] == pytest.approx(3e-4) and out["inside"][2] is False
    if out["fifo"]:
        assert out["inside"][0] == os.SCHED_FIFO
    assert out["after"] == out["before"]
    assert out["locked_kb"] == 0


def test_rt_options_from_config_name_the_key_and_range():
    assert load_section(RtOptions, {"priority": 50, "cpu": 1}, "realtime") == RtOptions(priority=50, cpu=1)
    with pytest.raises(ConfigError) as ei:
        load_section(RtOptions, {"priority": 120, "lock_memroy": False}, "realtime")
    msg = str(ei.value)
    assert "realtime.priority: 120 is out of range" in msg and "[0, 99]" in msg
    assert "realtime.lock_memroy: unknown key; did you mean 'lock_memory'?" in msg


def test_priority_zero_leaves_the_scheduling_alone():
    # [realtime] priority = 0: a realtime run on a shared machine (or a with/without
    # comparison) keeps the policy it was started with, and says nothing was refused.
    from hil.rig import rigconfig, runner

    cfg = rigconfig.default(loop={"mode": "realtime"}, realtime={"priority": 0, "lock_memory": False})
    before = os.sched_getscheduler(0)
    warnings: list[str] = []
    with runner._realtime(cfg, lambda _m: None, warnings):
        inside = os.sched_getscheduler(0)
    assert inside == before == os.SCHED_OTHER
    assert not any("SCHED_FIFO" in w for w in warnings)


def test_priority_out_of_range_is_a_config_error():
    from hil.config import ConfigError
    from hil.rig import rigconfig

    with pytest.raises(ConfigError, match="priority"):
        rigconfig.default(realtime={"priority": -1})


_LOCK_PROBE = textwrap.dedent(
    """
    import json, sys
    sys.path.insert(0, {root!r})
    import numba, numpy as np  # large mappings (libllvmlite, OpenBLAS buffers), mostly untouched
    from hil.control.rt import configure_realtime, locked_resident_kb
    def rss_kb():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    before = rss_kb()
    rep = configure_realtime(priority=None, lock_memory=True, timer_slack_ns=None,
                             switch_interval_s=None, lock_on_fault={on_fault})
    locked = rss_kb()
    touched = np.ones(8 << 20)  # 64 MB touched after the lock: locked as it is faulted in
    print(json.dumps({{"before": before, "locked": locked, "report": rep.as_dict(),
                       "resident_after_touch": locked_resident_kb(), "rss_after_touch": rss_kb()}}))
    """
)


def _can_lock() -> bool:
    import resource

    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == resource.RLIM_INFINITY


@pytest.mark.skipif(not _can_lock(), reason="needs root or an unlimited RLIMIT_MEMLOCK")
def test_lock_on_fault_locks_what_is_touched_and_populates_nothing_else():
    out = {}
    for on_fault in (True, False):
        code = _LOCK_PROBE.format(root=str(ROOT), on_fault=on_fault)
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=60, check=False)  # fmt: skip
        assert res.returncode == 0, res.stderr
        out[on_fault] = json.loads(res.stdout.strip().splitlines()[-1])
    onfault, everything = out[True], out[False]
    assert onfault["report"]["lock_flags"] == "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT"
    assert everything["report"]["lock_flags"] == "MCL_CURRENT|MCL_FUTURE"
    # without MCL_ONFAULT the lock faults in every mapped page: numba's and numpy's libraries
    # and buffers, >100 MB that the process never touched; with it, the resident set stays
    assert everything["locked"] - everything["before"] > 100_000
    assert onfault["locked"] - onfault["before"] < 10_000
    # what was resident is locked, and so is what is touched after the lock
    assert onfault["report"]["locked_resident_kb"] >= 0.9 * onfault["locked"]
    assert onfault["resident_after_touch"] >= onfault["report"]["locked_resident_kb"] + 60_000
    # VmLck counts the locked mappings' size, not what is resident: the report has both
    assert onfault["report"]["vm_locked_kb"] > 2 * onfault["report"]["locked_resident_kb"]

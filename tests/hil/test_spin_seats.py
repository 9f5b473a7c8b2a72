"""hil.rig.spin_seats: one busy-polling realtime master per two CPUs of the host; a rig that
finds every seat taken blocks on its reads instead, and a seat never outlives its process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hil.rig import rigconfig, runner, spin_seats


def test_one_seat_per_two_cpus_and_at_least_one() -> None:
    assert [spin_seats.seat_count(c) for c in (1, 2, 3, 4, 8)] == [1, 1, 1, 2, 4]


def _holder(root: Path, seats: int) -> subprocess.Popen:
    """Another process that takes a seat and keeps it (60 s, or until killed)."""
    code = (
        "import sys, time; from pathlib import Path; from hil.rig import spin_seats; "
        f"s = spin_seats.take_seat({seats}, root=Path({str(root)!r})); "
        "print(s.index if s else 'none', flush=True); time.sleep(60)"
    )
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def test_seats_are_taken_until_none_is_left_and_given_back(tmp_path: Path) -> None:
    other = _holder(tmp_path, 2)
    try:
        assert other.stdout is not None and other.stdout.readline().strip() == "0"
        mine = spin_seats.take_seat(2, root=tmp_path)
        assert mine is not None and mine.index == 1
        again = spin_seats.take_seat(2, root=tmp_path)  # this process: the same seat, counted
        assert again is not None and again.index == 1
        third = _holder(tmp_path, 2)
        try:
            assert third.stdout is not None and third.stdout.readline().strip() == "none"
        finally:
            third.kill()
            third.wait()
        mine.release()
        again.release()  # the last release frees it
        fourth = _holder(tmp_path, 2)
        try:
            assert fourth.stdout is not None and fourth.stdout.readline().strip() == "1"
        finally:
            fourth.kill()
            fourth.wait()
    finally:
        other.kill()
        other.wait()
    assert oct(tmp_path.stat().st_mode & 0o7777) == oct(0o1777)  # every user's rigs count here


def test_a_killed_holder_gives_its_seat_back(tmp_path: Path) -> None:
    holder = _holder(tmp_path, 1)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "0"
        assert spin_seats.take_seat(1, root=tmp_path) is None
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(10)
        deadline = time.monotonic() + 5
        seat = None
        while seat is None and time.monotonic() < deadline:
            seat = spin_seats.take_seat(1, root=tmp_path)
        assert seat is not None, "the seat of a process killed with SIGKILL stayed taken"
        seat.release()
    finally:
        holder.kill()


def _cfg(target: str, mode: str = "realtime") -> rigconfig.RigConfig:
    return rigconfig.build({"rig": {"target": target}, "loop": {"mode": mode}})


def test_a_realtime_master_polls_only_with_a_seat_and_a_cpu_to_spare(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(spin_seats, "SEAT_DIR", tmp_path)
    monkeypatch.setattr(spin_seats, "cpu_count", lambda: 4)
    assert spin_seats.seat_count() == 2 and spin_seats.polling_allowed()
    monkeypatch.setattr(spin_seats, "seat_count", lambda cpus=None: 1)
    logs: list[str] = []
    first, seat = runner._take_spin_seat(_cfg("sim-target"), logs.append)
    assert seat is not None and first.loop.read_spin_s == _cfg("sim-target").loop.read_spin_s > 0
    assert logs == []
    seat.release()
    other = _holder(tmp_path, 1)  # another rig of this host holds the only seat
    try:
        assert other.stdout is not None and other.stdout.readline().strip() == "0"
        second, none = runner._take_spin_seat(_cfg("drives"), logs.append)
        assert none is None and second.loop.read_spin_s == 0.0
        assert len(logs) == 1 and "other realtime rigs run on this host" in logs[0]
        assert "without polling (read_spin_s = 0)" in logs[0]
    finally:
        other.kill()
        other.wait()
    # a seat, but two CPUs: none to spare for polling (this host)
    monkeypatch.setattr(spin_seats, "cpu_count", lambda: 2)
    logs.clear()
    third, seat = runner._take_spin_seat(_cfg("sim-target"), logs.append)
    assert seat is not None and third.loop.read_spin_s == 0.0
    assert len(logs) == 1 and "2 CPU(s): none to spare for polling" in logs[0]
    seat.release()
    # neither lockstep nor the embedded emulator (pumped by the loop itself) takes a seat
    for cfg in (_cfg("sim-target", "lockstep"), _cfg("embedded")):
        same, none = runner._take_spin_seat(cfg, logs.append)
        assert none is None and same.loop.read_spin_s == cfg.loop.read_spin_s

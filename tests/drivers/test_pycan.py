"""drivers.pycan: python-can imported without asammdf (and the pandas it pulls in) until a .mf4
log is opened, and .mf4 logs still written and read by python-can as if nothing were deferred.

Each case runs in a fresh interpreter: what is under test is the first `import can` of a
process (this suite's own process imported python-can long ago)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _fresh(code: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("first", ["drivers", "hil.rig", "sim_target"])
def test_importing_python_can_after_the_project_imports_no_asammdf(first: str) -> None:
    got = _fresh(
        f"""
        import json, sys
        import {first}
        import can
        can.Bus(interface="virtual", channel="pycan-test").shutdown()
        print(json.dumps({{m: m in sys.modules for m in ("can", "asammdf", "pandas", "canmatrix")}}))
        """
    )
    assert got == {"can": True, "asammdf": False, "pandas": False, "canmatrix": False}


def test_a_mf4_log_is_written_and_read_by_python_can_and_read_by_asammdf(tmp_path: Path) -> None:
    path = tmp_path / "run.mf4"
    got = _fresh(
        f"""
        import json, sys
        import hil.rig, can
        before = "asammdf" in sys.modules
        w = can.Logger({str(path)!r})  # python-can's own Logger picks MF4Writer by the suffix
        for i in range(5):
            w.on_message_received(can.Message(timestamp=100.0 + i, arbitration_id=0x181 + i,
                                              data=bytes([i, 2 * i]), is_extended_id=False))
        w.stop()
        back = [(m.timestamp, m.arbitration_id, list(m.data)) for m in can.LogReader({str(path)!r})]
        print(json.dumps({{"before": before, "after": "asammdf" in sys.modules, "back": back}}))
        """
    )
    assert got["before"] is False and got["after"] is True
    assert [(a, list(d)) for _, a, d in got["back"]] == [(0x181 + i, [i, 2 * i]) for i in range(5)]
    assert [round(t - got["back"][0][0], 6) for t, _, _ in got["back"]] == [0.0, 1.0, 2.0, 3.0, 4.0]
    # an independent reader of the file: asammdf itself, in this process
    from asammdf import MDF

    ids = MDF(path).get("CAN_DataFrame.ID")
    assert [int(x) for x in ids.samples] == [0x181 + i for i in range(5)]


def test_the_writer_works_when_asammdf_was_imported_before_or_after_python_can(tmp_path: Path) -> None:
    for order, path in (("before", tmp_path / "a.mf4"), ("after", tmp_path / "b.mf4")):
        got = _fresh(
            f"""
            import json
            import hil.rig
            {"import asammdf" if order == "before" else ""}
            import can
            {"import asammdf" if order == "after" else ""}
            import can.io.mf4 as mf4
            deferred = mf4.asammdf is None
            w = can.MF4Writer({str(path)!r})
            w.on_message_received(can.Message(timestamp=1.0, arbitration_id=0x77, data=b"\\x01"))
            w.stop()
            ids = [m.arbitration_id for m in can.LogReader({str(path)!r})]
            print(json.dumps({{"deferred": deferred, "ids": ids}}))
            """
        )
        # After: a user's import of asammdf is not refused, and the writer brings it to
        # python-can when it is made. Before: asammdf imports python-can itself, whose
        # can.io.mf4 then meets a half-imported asammdf and has none (python-can's own
        # circular import: its MF4Writer raises NotImplementedError without drivers.pycan);
        # here the writer brings it too.
        assert got == {"deferred": True, "ids": [0x77]}, order

"""The control plane end to end with real Zenoh sessions on 127.0.0.1: a stand-in control
process (tests/telemetry/standin.py: a real TelemetryPublisher, its real relay process, a thread
that takes and answers the commands) whose relay listens as a peer with Zenoh user/password
authentication and the access control of hil.telemetry.control; clients are
`ControlClient`s and raw Zenoh sessions. Issue 21 points 5 and 6 (the control-plane half).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from hil.cli import main as hil_main
from hil.ports import free_tcp_port
from hil.telemetry.control import ControlOptions, client_config_json5
from hil.telemetry.control_client import ControlClient, ControlUnreachableError
from hil.telemetry.zenoh_config import ZenohOptions
from tests.telemetry.pki import users
from tests.telemetry.standin import StandIn

ROOT = Path(__file__).resolve().parents[2]
RIG = "cp1"


def wait_until(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """The rig RIG listening on loopback with usrpwd + ACL: alice operates, bob only reads."""
    folder = tmp_path_factory.mktemp("cp-lab")
    dictionary, pw = users(folder, {"alice": "alice-secret", "bob": "bob-secret"})
    port = free_tcp_port()
    control = ControlOptions(enabled=True, auth="usrpwd", users_file=str(dictionary), operators=("alice",))
    with StandIn(RIG, ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), control) as rig:
        yield {"rig": rig, "endpoint": f"tcp/127.0.0.1:{port}", "pw": pw}


def client(lab, user: str | None = None, **kw) -> ControlClient:
    creds = {"user": user, "password_file": str(lab["pw"][user])} if user else {}
    return ControlClient(RIG, lab["endpoint"], **creds, **kw)


def session(lab, user: str) -> zenoh.Session:
    cfg = client_config_json5(lab["endpoint"], user=user, password_file=str(lab["pw"][user]))
    return zenoh.open(zenoh.Config.from_json5(cfg))


def test_an_operator_commands_and_the_control_process_gets_exactly_that(lab):
    rig = lab["rig"]
    n0 = len(rig.commands())
    with client(lab, "alice") as ctl:
        status = ctl.status()
        reply = ctl.gains_set(alpha1=400.0, ks0=0.5, command_id="g-1")
        stop = ctl.stop(category=0)
    assert status["ok"] and status["op"] == "status" and status["state"] == "holding"
    assert reply["ok"] and reply["op"] == "gains" and reply["id"] == "g-1" and reply["cycle"] > 0
    assert stop["ok"] and stop["op"] == "stop"
    assert rig.commands()[n0:] == [
        {"op": "status"},
        {"set": {"alpha1": 400.0, "ks0": 0.5}, "id": "g-1", "op": "gains"},
        {"category": 0, "op": "stop"},
    ]


def test_a_session_without_credentials_or_with_a_wrong_password_cannot_command(lab, tmp_path):
    rig = lab["rig"]
    n0 = len(rig.commands())
    with client(lab) as anonymous, pytest.raises(ControlUnreachableError, match="cannot reach"):
        anonymous.estop()
    wrong = tmp_path / "wrong.pw"
    wrong.write_text("not-alices-password\n")
    os.chmod(wrong, 0o600)
    with (
        ControlClient(RIG, lab["endpoint"], user="alice", password_file=str(wrong)) as ctl,
        pytest.raises(ControlUnreachableError, match="cannot reach"),
    ):
        ctl.estop()
    time.sleep(0.2)  # what would have arrived by now
    assert rig.commands()[n0:] == []


def test_a_reader_reads_telemetry_but_cannot_command(lab):
    rig = lab["rig"]
    n0 = len(rig.commands())
    s = session(lab, "bob")
    try:
        events = s.declare_subscriber(f"hil/{RIG}/events", zenoh.handlers.FifoChannel(64))
        time.sleep(0.3)  # the subscription reaches the relay
        rig.emit("note", text="hello bob")
        got = []
        assert wait_until(lambda: got.append(events.try_recv()) or any(g is not None for g in got), 5.0)
        texts = [json.loads(g.payload.to_bytes()) for g in got if g is not None]
        assert any(t.get("text") == "hello bob" for t in texts), texts
        status = [r.ok.payload.to_bytes() for r in s.get(f"hil/{RIG}/status", timeout=5.0) if r.ok]
        assert status and json.loads(status[0])["state"] == "holding"
        # the same session, on the control keys: silence (the ACL denies), nothing reaches the loop
        assert list(s.get(f"hil/{RIG}/control/estop", payload=b"{}", timeout=1.0)) == []
    finally:
        s.close()
    with client(lab, "bob") as ctl, pytest.raises(ControlUnreachableError, match="nobody answered"):
        ctl.estop()
    assert rig.commands()[n0:] == []


def test_a_command_for_another_rig_never_reaches_this_one(lab):
    rig = lab["rig"]
    n0 = len(rig.commands())
    alice = {"user": "alice", "password_file": str(lab["pw"]["alice"])}
    with (
        ControlClient("cp2", lab["endpoint"], **alice) as other,
        pytest.raises(ControlUnreachableError, match="nobody answered"),
    ):
        other.estop()
    s = session(lab, "alice")
    try:  # a wildcard over rigs is not this rig's key: the ACL denies it, the relay never sees it
        for key in ("hil/*/control/estop", "hil/**", f"hil/{RIG}/control/**"):
            replies = [r.ok.payload.to_bytes() for r in s.get(key, payload=b"{}", timeout=1.0) if r.ok]
            assert not any(b'"op": "estop"' in r or b'"ok": true' in r for r in replies), (key, replies)
    finally:
        s.close()
    assert rig.commands()[n0:] == []


MALFORMED = [
    (b"not json", "not JSON"),
    (b"[1, 2]", "must be a JSON object, not list"),
    (b'"estop"', "must be a JSON object, not str"),
    (b"\xff\xfe\x00\x01binary", "not UTF-8"),
    (b'{"category": NaN}', "not JSON"),
    (b'{"x": "' + b"a" * 4000 + b'"}', "at most 3900"),
    (b'{"op": "estop"}', "op 'estop' sent to the key of op 'stop'"),
    (b'{"id": 12}', "id: a string"),
    (b'{"id": "' + b"i" * 65 + b'"}', "id: a string of at most 64"),
]


@pytest.mark.parametrize(("payload", "reason"), MALFORMED, ids=[r for _, r in MALFORMED])
def test_malformed_payloads_are_refused_with_a_reason_and_reach_nothing(lab, payload, reason):
    rig = lab["rig"]
    n0 = len(rig.commands())
    with client(lab, "alice") as ctl:
        reply = ctl.send_raw("stop", payload)
        assert reply["ok"] is False and reason in reply["error"], reply
        assert reply["cycle"] is None  # the relay refused it: it never reached a cycle
        assert ctl.status()["ok"]  # and the plane goes on
    assert rig.commands()[n0:] == [{"op": "status"}]


def test_an_unknown_op_and_a_missing_field_are_refusals(lab):
    with client(lab, "alice") as ctl:
        s = ctl._session()
        replies, _ = s.get(f"hil/{RIG}/control/explode", b"{}", 5.0)
        assert replies and json.loads(replies[0][1])["error"].startswith("unknown op 'explode'")
        missing = ctl.command("gains")  # no "set": the control process refuses, at a cycle
        assert missing["ok"] is False and "missing set" in missing["error"] and missing["cycle"] > 0


def test_a_client_that_disappears_mid_command_leaves_nothing_behind(lab):
    rig = lab["rig"]
    n0 = len(rig.commands())
    code = (
        "import sys, time\n"
        "from hil.telemetry.control_client import ControlClient\n"
        f"c = ControlClient({RIG!r}, {lab['endpoint']!r}, user='alice',\n"
        f"                  password_file={str(lab['pw']['alice'])!r})\n"
        "c.hold()\n"
    )
    rig.hold_answers.set()  # the control process takes the command and answers later
    child = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT))
    )
    try:
        assert wait_until(lambda: len(rig.commands()) > n0, 20.0), "the command never arrived"
        os.kill(child.pid, signal.SIGKILL)  # gone while its command is in flight
        child.wait(10)
    finally:
        rig.hold_answers.clear()
        if child.poll() is None:
            child.kill()
    ring = rig.pub._shm
    assert wait_until(lambda: int(ring.ctrl[25]) == int(ring.ctrl[24]), 5.0)  # C_CMD_R == C_CMD_W
    with client(lab, "alice") as ctl:
        assert ctl.status()["ok"]  # the relay and the control side go on
    counters = rig.pub.stats()["relay_process"]
    # every command forwarded got its answer (the dead querier's one went nowhere), none waits
    assert counters["commands_forwarded"] == counters["commands_answered"], counters
    assert counters["commands_timed_out"] == 0 and counters["command_replies_lost"] == 0, counters
    assert rig.commands()[n0] == {"op": "hold"}


def test_a_thousand_commands_a_second_are_all_answered_or_refused_busy(lab):
    rig = lab["rig"]
    n0 = len(rig.commands())
    before = rig.pub.stats()["relay_process"]
    s = session(lab, "alice")
    pending = []
    try:
        rate_hz, seconds = 1000, 3.0
        n = int(rate_hz * seconds)
        t0 = time.monotonic()
        for i in range(n):
            deadline = t0 + i / rate_hz
            while (now := time.monotonic()) < deadline:
                time.sleep(max(0.0, deadline - now - 0.0002))
            payload = json.dumps({"set": {"alpha1": float(i)}, "id": f"f{i}"}).encode()
            pending.append(s.get(f"hil/{RIG}/control/gains", payload=payload, timeout=10.0))
        sent_s = time.monotonic() - t0
        replies = []
        for handler in pending:
            got = [json.loads(r.ok.payload.to_bytes()) for r in handler if r.ok]
            replies.append(got)
    finally:
        s.close()
    assert sent_s < seconds * 1.5, f"sent {n} in {sent_s:.2f} s"  # the rate held (roughly)
    assert all(len(r) == 1 for r in replies), "a command without exactly one reply"
    ok = [r[0] for r in replies if r[0]["ok"]]
    busy = [r[0] for r in replies if not r[0]["ok"]]
    assert all(b["error"].startswith("busy") for b in busy), busy[:3]
    assert len(ok) + len(busy) == n
    assert [r["id"] for r in ok] == [c["id"] for c in rig.commands()[n0:]]  # in order, none lost
    after = rig.pub.stats()["relay_process"]
    assert after["commands_forwarded"] - before["commands_forwarded"] == len(ok)
    assert after["commands_busy"] - before["commands_busy"] == len(busy)
    assert after["commands_timed_out"] == before["commands_timed_out"]


def test_hil_ctl_exit_codes(lab, capsys, tmp_path):
    alice = ["--connect", lab["endpoint"], "--user", "alice", "--password-file", str(lab["pw"]["alice"])]
    assert hil_main(["ctl", "--rig", RIG, *alice, "gains", "set", "alpha1=400", "ks0=0.5"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["ok"] is True
    assert lab["rig"].commands()[-1] == {"set": {"alpha1": 400.0, "ks0": 0.5}, "op": "gains"}
    # a refusal: non-zero and the reason on stderr
    assert hil_main(["ctl", "--rig", RIG, *alice, "--id", "x" * 65, "hold"]) == 1
    assert "refused: id: a string of at most 64 characters" in capsys.readouterr().err
    # a bad command line
    assert hil_main(["ctl", "--rig", RIG, *alice, "gains", "set", "alpha1=fast"]) == 2
    assert "'fast' is not a number" in capsys.readouterr().err
    # unreachable: its own code and a clear message (nothing listens there)
    dead = ["--connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--user", "alice"]
    assert hil_main(["ctl", "--rig", RIG, *dead, "--password-file", str(lab["pw"]["alice"]), "status"]) == 3
    assert "cannot reach tcp/127.0.0.1:" in capsys.readouterr().err
    # a password file others can read is refused before anything is sent
    loose = tmp_path / "loose.pw"
    loose.write_text("alice-secret\n")
    os.chmod(loose, 0o644)
    assert hil_main(["ctl", "--rig", RIG, "--connect", lab["endpoint"], "--user", "alice",
                     "--password-file", str(loose), "status"]) == 2  # fmt: skip
    assert "chmod 600" in capsys.readouterr().err


def test_the_relay_answers_for_a_control_process_that_does_not_answer_and_when_busy():
    """A stand-in that takes the commands and never answers (a stalled loop): the first
    CMD_SLOTS commands fill the queue, the next are refused busy at once, and the queued ones
    get the relay's own answer after 2 s."""
    port = free_tcp_port()
    opts = ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",))
    with StandIn("cpmute", opts, ControlOptions(enabled=True), answer=False) as rig:
        s = zenoh.open(zenoh.Config.from_json5(client_config_json5(f"tcp/127.0.0.1:{port}")))
        try:
            t0 = time.monotonic()
            handlers = [s.get("hil/cpmute/control/hold", payload=b"{}", timeout=10.0) for _ in range(70)]
            replies = [[json.loads(r.ok.payload.to_bytes()) for r in h if r.ok] for h in handlers]
            waited_s = time.monotonic() - t0
        finally:
            s.close()
        errors = [r[0]["error"] for r in replies]
    assert sum(e.startswith("busy: 64 commands wait") for e in errors) == 6
    assert sum("did not answer within 2 s" in e for e in errors) == 64
    assert len(rig.commands()) == 64
    assert 2.0 <= waited_s < 6.0


def test_no_socket_of_the_relay_serving_the_control_plane_is_bound_to_a_wildcard_address(lab):
    """Issue 21 point 5 for the control plane (the CAN side: tests/drivers/test_bus_binding.py):
    the relay, with its queryables declared and an operator connected, listens on loopback only."""
    from tests.drivers.test_bus_binding import _inet_sockets

    relay_pid = lab["rig"].pub.stats()["relay_process"]["pid"]
    with client(lab, "alice") as ctl:
        assert ctl.status()["ok"]
        sockets = _inet_sockets({relay_pid})
    assert sockets, "the relay has no IP socket: nothing was checked"
    assert not [s for s in sockets if set(s[2]) == {"0"}], sockets
    assert all(s[2] in ("0100007F", "00000000000000000000000001000000") for s in sockets), sockets

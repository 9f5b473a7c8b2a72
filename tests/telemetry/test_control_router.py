"""Rigs and their users meeting at a `hil router` (the real command, a child process) that
authenticates every session (Zenoh user/password) and enforces the access control of
`--allow-rig` / `--operator`: two stand-in rigs connect as clients, each relay logged in as its
rig; operators, a reader, an anonymous session and an impostor rig try to command them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from hil.ports import free_tcp_port
from hil.telemetry.control import ControlOptions, client_config_json5
from hil.telemetry.control_client import ControlClient, ControlUnreachableError
from hil.telemetry.zenoh_config import ZenohOptions
from tests.telemetry.pki import users
from tests.telemetry.standin import StandIn

ROOT = Path(__file__).resolve().parents[2]
ACCOUNTS = {"rig-ra": "pa", "rig-rb": "pb", "alice": "pw-alice", "carol": "pw-carol", "bob": "pw-bob"}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    folder = tmp_path_factory.mktemp("router-site")
    dictionary, pw = users(folder, ACCOUNTS)
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = [
        sys.executable, "-m", "hil", "router", "--listen", endpoint, "--users-file", str(dictionary),
        "--allow-rig", "ra=rig-ra", "--allow-rig", "rb=rig-rb", "--operator", "ra=alice",
        "--operator", "rb=carol",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    router = subprocess.Popen(argv, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        line = router.stderr.readline()
        assert "hil router: listening on" in line, line + (router.stderr.read() if router.poll() else "")

        def rig(name: str, operator: str) -> StandIn:
            control = ControlOptions(
                enabled=True, auth="usrpwd", user=f"rig-{name}", password_file=str(pw[f"rig-{name}"]),
                operators=(operator,),
            )  # fmt: skip
            return StandIn(name, ZenohOptions.client_of(endpoint), control)

        with rig("ra", "alice") as ra, rig("rb", "carol") as rb:
            time.sleep(0.3)  # the relays' queryables reach the router
            yield {"endpoint": endpoint, "pw": pw, "ra": ra, "rb": rb}
    finally:
        router.terminate()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()


def ctl(site, rig: str, user: str) -> ControlClient:
    return ControlClient(rig, site["endpoint"], user=user, password_file=str(site["pw"][user]))


def test_each_operator_commands_their_own_rig_only(site):
    ra, rb = site["ra"], site["rb"]
    na, nb = len(ra.commands()), len(rb.commands())
    with ctl(site, "ra", "alice") as alice_a, ctl(site, "rb", "alice") as alice_b:
        assert alice_a.gains_set(alpha1=1.0)["ok"]
        with pytest.raises(ControlUnreachableError, match="nobody answered"):
            alice_b.estop()
    with ctl(site, "rb", "carol") as carol_b, ctl(site, "ra", "carol") as carol_a:
        assert carol_b.hold()["ok"]
        with pytest.raises(ControlUnreachableError, match="nobody answered"):
            carol_a.estop()
    assert ra.commands()[na:] == [{"set": {"alpha1": 1.0}, "op": "gains"}]
    assert rb.commands()[nb:] == [{"op": "hold"}]


def test_a_reader_reads_status_through_the_router_but_cannot_command(site):
    ra = site["ra"]
    n0 = len(ra.commands())
    cfg = client_config_json5(site["endpoint"], user="bob", password_file=str(site["pw"]["bob"]))
    with zenoh.open(zenoh.Config.from_json5(cfg)) as s:
        status = [r.ok.payload.to_bytes() for r in s.get("hil/ra/status", timeout=5.0) if r.ok]
        assert status and b'"state": "holding"' in status[0]
    with ctl(site, "ra", "bob") as bob, pytest.raises(ControlUnreachableError, match="nobody answered"):
        bob.estop()
    assert ra.commands()[n0:] == []


def test_a_session_without_credentials_cannot_even_connect(site):
    n0 = len(site["ra"].commands())
    with (
        ControlClient("ra", site["endpoint"]) as anonymous,
        pytest.raises(ControlUnreachableError, match="cannot reach"),
    ):
        anonymous.estop()
    assert site["ra"].commands()[n0:] == []


def test_another_rig_cannot_pose_as_this_one(site):
    """rb's relay identity declares a queryable on ra's control keys: the router does not let
    the declaration in, so alice's command reaches ra alone and ra answers it."""
    ra = site["ra"]
    n0 = len(ra.commands())
    cfg = client_config_json5(site["endpoint"], user="rig-rb", password_file=str(site["pw"]["rig-rb"]))
    with zenoh.open(zenoh.Config.from_json5(cfg)) as impostor:
        fake = impostor.declare_queryable("hil/ra/control/*", zenoh.handlers.FifoChannel(16))
        time.sleep(0.3)
        alice_cfg = client_config_json5(
            site["endpoint"], user="alice", password_file=str(site["pw"]["alice"])
        )
        with zenoh.open(zenoh.Config.from_json5(alice_cfg)) as alice:
            # every queryable that matches, not the best one: an admitted impostor would get it
            handler = alice.get(
                "hil/ra/control/estop", payload=b"{}", target=zenoh.QueryTarget.ALL, timeout=5.0
            )
            replies = [json.loads(r.ok.payload.to_bytes()) for r in handler if r.ok]
        assert len(replies) == 1 and replies[0]["op"] == "estop" and replies[0]["state"] == "holding"
        assert fake.try_recv() is None
    assert ra.commands()[n0:] == [{"op": "estop"}]

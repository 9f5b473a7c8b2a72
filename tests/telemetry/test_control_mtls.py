"""TLS with client certificates (mutual TLS) and the access control by certificate common
name, on a stand-in rig whose relay listens on tls/127.0.0.1 (certificates made at test time
with openssl, tests/telemetry/pki.py)."""

from __future__ import annotations

import json

import pytest
import zenoh

from hil.ports import free_tcp_port
from hil.telemetry.control import ControlOptions, client_config_json5
from hil.telemetry.control_client import ControlClient, ControlUnreachableError
from hil.telemetry.zenoh_config import ZenohOptions
from tests.telemetry.pki import pki
from tests.telemetry.standin import StandIn

RIG = "tls1"


@pytest.fixture(scope="module")
def tls_lab(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mtls")
    certs = pki(folder / "ca", ["rig-tls1", "alice", "bob"])
    rogue = pki(folder / "rogue", ["alice"])  # a CN the ACL names, from a CA nobody trusts
    port = free_tcp_port()
    cert, key = certs["rig-tls1"]
    control = ControlOptions(
        enabled=True, auth="mtls", tls_ca=str(folder / "ca" / "ca.pem"), tls_cert=str(cert), tls_key=str(key),
        operators=("alice",),
    )  # fmt: skip
    with StandIn(RIG, ZenohOptions(listen=(f"tls/127.0.0.1:{port}",)), control) as rig:
        yield {
            "rig": rig,
            "endpoint": f"tls/127.0.0.1:{port}",
            "certs": certs,
            "rogue": rogue,
            "folder": folder,
        }


def client(lab, name: str, ca_of: str = "ca", certs: str = "certs") -> ControlClient:
    cert, key = lab[certs][name]
    return ControlClient(
        RIG, lab["endpoint"], cert=str(cert), key=str(key), ca=str(lab["folder"] / ca_of / "ca.pem")
    )


def test_the_operators_certificate_commands(tls_lab):
    rig = tls_lab["rig"]
    n0 = len(rig.commands())
    with client(tls_lab, "alice") as alice:
        assert alice.gains_set(alpha1=2.0)["ok"]
    assert rig.commands()[n0:] == [{"set": {"alpha1": 2.0}, "op": "gains"}]


def test_another_certificate_of_the_same_ca_reads_but_cannot_command(tls_lab):
    rig = tls_lab["rig"]
    n0 = len(rig.commands())
    cert, key = tls_lab["certs"]["bob"]
    ca = str(tls_lab["folder"] / "ca" / "ca.pem")
    cfg = client_config_json5(tls_lab["endpoint"], cert=str(cert), key=str(key), ca=ca)
    with zenoh.open(zenoh.Config.from_json5(cfg)) as s:
        status = [
            json.loads(r.ok.payload.to_bytes()) for r in s.get(f"hil/{RIG}/status", timeout=5.0) if r.ok
        ]
        assert status and status[0]["state"] == "holding"
    with client(tls_lab, "bob") as bob, pytest.raises(ControlUnreachableError, match="nobody answered"):
        bob.estop()
    assert rig.commands()[n0:] == []


def test_no_certificate_or_one_of_another_ca_cannot_connect(tls_lab):
    rig = tls_lab["rig"]
    n0 = len(rig.commands())
    ca = str(tls_lab["folder"] / "ca" / "ca.pem")
    with (
        ControlClient(RIG, tls_lab["endpoint"], ca=ca) as no_cert,
        pytest.raises(ControlUnreachableError, match="cannot reach"),
    ):
        no_cert.estop()
    # "alice" by name, signed by a CA the rig does not trust (and trusting that CA ourselves)
    with (
        client(tls_lab, "alice", ca_of="rogue", certs="rogue") as rogue,
        pytest.raises(ControlUnreachableError, match="cannot reach"),
    ):
        rogue.estop()
    assert rig.commands()[n0:] == []

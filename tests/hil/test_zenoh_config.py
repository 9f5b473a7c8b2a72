"""hil.telemetry.zenoh_config: loopback-safe configs, refusal of bad or exposed endpoints."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh

from hil.config import ConfigError, load_section
from hil.telemetry.zenoh_config import (
    DEFAULT_PEER_PORT,
    ZenohConfigError,
    ZenohOptions,
    build_config_json5,
    parse_endpoint,
    router_config_json5,
    validate_rig_name,
)


def test_module_is_pure():
    # importing the config builder must not import zenoh (the rig config and tools use it)
    code = "import sys, hil.telemetry.zenoh_config; print('zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_default_is_loopback_peer_without_scouting():
    doc = json.loads(build_config_json5(ZenohOptions()))
    assert doc["mode"] == "peer"
    assert doc["listen"]["endpoints"] == [f"tcp/127.0.0.1:{DEFAULT_PEER_PORT}"]
    assert doc["connect"]["endpoints"] == []
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["scouting"]["gossip"]["enabled"] is False
    assert doc["transport"]["link"]["tx"]["queue"]["congestion_control"]["drop"]["wait_before_drop"] == 50


def test_client_config():
    o = ZenohOptions.client_of("tcp/127.0.0.1:7447", rig="rig-2")
    doc = json.loads(build_config_json5(o))
    assert doc["mode"] == "client"
    assert doc["listen"]["endpoints"] == []
    assert doc["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["scouting"]["gossip"]["enabled"] is False


def test_router_config():
    doc = json.loads(router_config_json5(["tcp/127.0.0.1:7447"]))
    assert doc["mode"] == "router"
    assert doc["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["scouting"]["gossip"]["enabled"] is False


def test_zenoh_accepts_the_generated_configs():
    for text in (
        build_config_json5(ZenohOptions()),
        build_config_json5(ZenohOptions.client_of("tcp/[::1]:7447")),
        router_config_json5(),
    ):
        cfg = zenoh.Config.from_json5(text)
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False


@pytest.mark.parametrize(
    "listen, words",
    [
        ("tcp/0.0.0.0:7448", ["every interface"]),
        ("tcp/[::]:7448", ["every interface"]),
        ("tcp/192.168.1.20:7448", ["not a loopback", "allow_non_loopback"]),
        ("tcp/example.org:7448", ["not a loopback"]),
    ],
)
def test_non_loopback_listen_refused_with_reason(listen, words):
    with pytest.raises(ZenohConfigError) as ei:
        ZenohOptions(listen=(listen,))
    msg = str(ei.value)
    assert listen in msg
    for w in words:
        assert w in msg


def test_non_loopback_allowed_explicitly_but_never_all_interfaces():
    o = ZenohOptions(listen=("tcp/192.168.1.20:7448",), allow_non_loopback=True)
    assert json.loads(build_config_json5(o))["listen"]["endpoints"] == ["tcp/192.168.1.20:7448"]
    with pytest.raises(ZenohConfigError, match="every interface"):
        ZenohOptions(listen=("tcp/0.0.0.0:7448",), allow_non_loopback=True)


def test_non_loopback_connect_refused():
    with pytest.raises(ZenohConfigError, match=r"not a loopback address\. Connecting to it"):
        ZenohOptions.client_of("tcp/10.0.0.5:7447")
    assert ZenohOptions.client_of("tcp/10.0.0.5:7447", allow_non_loopback=True).connect == (
        "tcp/10.0.0.5:7447",
    )


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("127.0.0.1:7448", "<proto>/<host>:<port>"),
        ("tcp/127.0.0.1", "missing ':<port>'"),
        ("tcp/127.0.0.1:99999", "outside 0..65535"),
        ("tcp/127.0.0.1:abc", "not a number"),
        ("serial/127.0.0.1:7448", "protocol 'serial'"),
        ("tcp/::1:7448", "brackets"),
        ("tcp/[zz]:7448", "not an IPv6 address"),
        ("tcp/127.0.0.1:7448#iface=lo", "not supported"),
        ("", "expected an endpoint"),
        (7448, "expected an endpoint"),
    ],
)
def test_bad_endpoints(text, fragment):
    with pytest.raises(ZenohConfigError) as ei:
        parse_endpoint(text, "listen[0]")
    assert fragment in str(ei.value)
    assert "listen[0]" in str(ei.value)


def test_endpoint_round_trip():
    assert str(parse_endpoint("tcp/[::1]:7447")) == "tcp/[::1]:7447"
    ep = parse_endpoint("udp/localhost:7000")
    assert ep.is_loopback and ep.port == 7000 and ep.proto == "udp"


@pytest.mark.parametrize(
    "kw, fragment",
    [
        ({"mode": "router"}, "mode"),
        ({"mode": "client"}, "client mode needs the router"),
        ({"mode": "client", "connect": ("tcp/127.0.0.1:7447",)}, "does not listen"),
        ({"listen": (), "connect": ()}, "can reach no one"),
        ({"connect": ("tcp/127.0.0.1:0",)}, "port 0"),
        ({"rig": "a/b"}, "rig name"),
        ({"rig": "*"}, "rig name"),
        ({"rig": ""}, "rig name"),
        ({"batch_cycles": 0}, "batch_cycles"),
        ({"batch_cycles": 2.5}, "batch_cycles"),
        ({"drop_wait_us": -1}, "drop_wait_us"),
        ({"listen": "tcp/127.0.0.1:7448"}, "list of endpoints"),
        ({"allow_non_loopback": "yes"}, "allow_non_loopback"),
        ({"relay": 1}, "relay"),
        ({"enabled": "no"}, "enabled"),
    ],
)
def test_bad_options(kw, fragment):
    with pytest.raises(ZenohConfigError) as ei:
        ZenohOptions(**kw)
    assert fragment in str(ei.value)


def test_router_refuses_port_zero_and_no_listener():
    with pytest.raises(ZenohConfigError, match="fixed port"):
        router_config_json5(["tcp/127.0.0.1:0"])
    with pytest.raises(ZenohConfigError, match="at least one"):
        router_config_json5([])
    with pytest.raises(ZenohConfigError, match="every interface"):
        router_config_json5(["tcp/0.0.0.0:7447"])


def test_from_toml_table_via_hil_config():
    o = load_section(
        ZenohOptions, {"mode": "client", "listen": [], "connect": ["tcp/127.0.0.1:7447"]}, "telemetry"
    )
    assert o.mode == "client" and o.connect == ("tcp/127.0.0.1:7447",)
    with pytest.raises(ConfigError) as ei:
        load_section(ZenohOptions, {"listen": ["tcp/0.0.0.0:7448"]}, "telemetry")
    assert "every interface" in str(ei.value)


def test_rig_names():
    assert validate_rig_name("bench-1.a_b") == "bench-1.a_b"
    with pytest.raises(ZenohConfigError):
        validate_rig_name("has space")
    with pytest.raises(ZenohConfigError):
        validate_rig_name(None)

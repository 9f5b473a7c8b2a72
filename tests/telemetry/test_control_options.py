"""`[control]` (hil.telemetry.control.ControlOptions): off by default, validated with the key
named, its cross checks with `[telemetry]` in the rig config, and the Zenoh security it puts in
the session's config (no session opened here)."""

from __future__ import annotations

import json
import os

import pytest

from hil.cli import main as hil_main
from hil.config import ConfigError
from hil.rig import rigconfig
from hil.telemetry.control import ControlOptions, relay_command, session_config_json5
from hil.telemetry.zenoh_config import ZenohConfigError, ZenohOptions
from tests.telemetry.pki import secret, users


def test_off_by_default_and_in_the_default_rig_config():
    assert ControlOptions().enabled is False and ControlOptions().auth == "none"
    assert rigconfig.default().control == ControlOptions()


def test_control_with_relay_off_is_a_config_error_naming_both_keys():
    with pytest.raises(ConfigError) as err:
        rigconfig.default(control={"enabled": True}, telemetry={"relay": False})
    assert "control.enabled = true with telemetry.relay = false" in str(err.value)


def test_control_off_loopback_needs_its_own_permission_and_authentication(tmp_path):
    lan = {"listen": ["tcp/192.0.2.10:7448"], "allow_non_loopback": True}
    with pytest.raises(ConfigError, match=r"set control\.allow_non_loopback = true"):
        rigconfig.default(control={"enabled": True}, telemetry=lan)
    with pytest.raises(
        ConfigError, match="allow_non_loopback: a control plane off loopback needs authentication"
    ):
        rigconfig.default(control={"enabled": True, "allow_non_loopback": True}, telemetry=lan)
    dictionary, _ = users(tmp_path, {"alice": "pw"})
    cfg = rigconfig.default(
        control={"enabled": True, "auth": "usrpwd", "users_file": str(dictionary), "operators": ["alice"],
                 "allow_non_loopback": True},
        telemetry=lan,
    )  # fmt: skip
    assert cfg.control.operators == ("alice",)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"auth": "none", "operators": ("alice",)}, "operators: set with auth = 'none'"),
        ({"auth": "kerberos"}, "auth: 'kerberos' is not one of none, usrpwd, mtls"),
        ({"auth": "mtls", "tls_ca": "/x.pem"}, "tls_cert, tls_key: auth = 'mtls' needs"),
        ({"auth": "usrpwd", "user": "alice"}, "user, password_file: give both"),
        ({"enabled": True, "auth": "usrpwd", "users_file": "USERS"}, "operators: with authentication on"),
        (
            {"auth": "usrpwd", "users_file": "/nonexistent/users"},
            "users_file: /nonexistent/users: cannot read",
        ),
        ({"auth": "usrpwd", "operators": ("al ice",)}, "operators[0]: 'al ice'"),
    ],
)
def test_bad_options_name_their_key(tmp_path, kwargs, message):
    if kwargs.get("users_file") == "USERS":
        kwargs = {**kwargs, "users_file": str(users(tmp_path, {"a": "b"})[0])}
    with pytest.raises(ZenohConfigError, match=message.replace("(", r"\(").replace("[", r"\[")):
        ControlOptions(**kwargs)


def test_secret_files_readable_by_others_are_refused(tmp_path):
    dictionary, _ = users(tmp_path, {"alice": "pw"})
    os.chmod(dictionary, 0o644)
    with pytest.raises(
        ZenohConfigError, match=r"users_file: .*readable by other users \(mode 644\).*chmod 600"
    ):
        ControlOptions(auth="usrpwd", users_file=str(dictionary))
    bad = secret(tmp_path / "bad-users.txt", "alice:pw\nnocolon\n")
    with pytest.raises(ZenohConfigError, match="line 2: expected 'user:password'"):
        ControlOptions(auth="usrpwd", users_file=str(bad))


def test_the_listening_sessions_config_denies_by_default_and_names_the_operators(tmp_path):
    dictionary, _ = users(tmp_path, {"alice": "pw", "bob": "pw2"})
    control = ControlOptions(enabled=True, auth="usrpwd", users_file=str(dictionary), operators=("alice",))
    doc = json.loads(session_config_json5(ZenohOptions(rig="lab"), control))
    assert doc["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(dictionary)
    acl = doc["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["lab-operators"] == {"id": "lab-operators", "usernames": ["alice"]}
    commanders = next(p for p in acl["policies"] if p["id"] == "lab-commanders")
    rules = {r["id"]: r for r in acl["rules"]}
    assert {k for r in commanders["rules"] for k in rules[r]["key_exprs"]} == {"hil/lab/control/*"}
    assert commanders["subjects"] == ["lab-operators"]
    # readers never put on the rig's keys: the session's put rules are egress only
    assert all(r["flows"] == ["egress"] for r in acl["rules"] if "put" in r["messages"])
    # scouting and gossip stay off, the endpoint stays loopback
    assert doc["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert doc["listen"]["endpoints"] == ["tcp/127.0.0.1:7448"]


def test_no_acl_in_the_session_of_a_rig_that_connects_to_a_router(tmp_path):
    _, pw = users(tmp_path, {"rig-lab": "pw"})
    control = ControlOptions(
        enabled=True, auth="usrpwd", user="rig-lab", password_file=str(pw["rig-lab"]), operators=("alice",)
    )
    doc = json.loads(session_config_json5(ZenohOptions.client_of("tcp/127.0.0.1:7447", rig="lab"), control))
    assert "access_control" not in doc  # the router enforces it
    assert doc["transport"]["auth"]["usrpwd"] == {"user": "rig-lab", "password": "pw"}


def test_without_authentication_the_session_config_is_the_plain_one():
    plain = json.loads(session_config_json5(ZenohOptions(), None))
    assert json.loads(session_config_json5(ZenohOptions(), ControlOptions(enabled=True))) == plain
    assert "access_control" not in plain and "auth" not in plain["transport"]


def test_relay_command_adds_the_op_and_keeps_the_rest():
    command, refused, command_id = relay_command("gains", b'{"set": {"alpha1": 400}, "id": "x"}')
    assert refused is None and command_id == "x"
    assert json.loads(command) == {"set": {"alpha1": 400}, "id": "x", "op": "gains"}
    assert json.loads(relay_command("status", b"")[0]) == {"op": "status"}


def test_router_security_flags_are_checked(tmp_path, capsys):
    dictionary, _ = users(tmp_path, {"rig-a": "p"})
    assert (
        hil_main(["router", "--operator", "a=alice", "--users-file", str(dictionary), "--duration", "0.1"])
        == 2
    )
    assert "give the rig's own identity too (--allow-rig a=NAME)" in capsys.readouterr().err
    assert hil_main(["router", "--allow-rig", "a=rig-a", "--duration", "0.1"]) == 2
    assert "access control needs authentication" in capsys.readouterr().err
    assert hil_main(["router", "--users-file", str(tmp_path / "none.txt"), "--duration", "0.1"]) == 2
    assert "--users-file: " in capsys.readouterr().err


def test_hil_ctl_run_builds_the_spec_command(tmp_path):
    from hil.cli import build_parser
    from hil.commands.ctl import build_command

    traj = tmp_path / "move.toml"
    traj.write_text('[trajectory]\nkind = "hold"\n\n[trajectory.hold]\nduration_s = 2.0\n')
    argv = ["ctl", "--rig", "r", "--id", "j1", "run", "--controller", "rise", "--trajectory", str(traj),
            "--cycles", "3", "--gains", "alpha1=400", "ks0=0.5"]  # fmt: skip
    op, cmd = build_command(build_parser().parse_args(argv))
    assert op == "run"
    assert cmd == {
        "controller": "rise",
        "trajectory": {"kind": "hold", "hold": {"duration_s": 2.0}},
        "cycles": 3,
        "gains": {"alpha1": 400.0, "ks0": 0.5},
        "id": "j1",
    }
    op, cmd = build_command(build_parser().parse_args(["ctl", "--rig", "r", "stop", "--category", "0"]))
    assert (op, cmd) == ("stop", {"category": 0})


def test_hil_ctl_run_builds_a_trial_with_its_guard_and_status_asks_for_one_job():
    from hil.cli import build_parser
    from hil.commands.ctl import build_command
    from hil.control.service import parse_command

    argv = ["ctl", "--rig", "r", "run", "--guard-tracking-rad", "0.1", "--guard-margin-m", "0.03",
            "--at-rest-rad-s", "0.01"]  # fmt: skip
    op, cmd = build_command(build_parser().parse_args(argv))
    assert (op, cmd) == (
        "run",
        {"guard": {"tracking_error_rad": 0.1, "workspace_margin_m": 0.03}, "at_rest_rad_s": 0.01},
    )
    assert parse_command({"op": op, **cmd})["guard"] == cmd["guard"]  # the service takes it as it is
    op, cmd = build_command(build_parser().parse_args(["ctl", "--rig", "r", "status", "--job", "7"]))
    assert (op, cmd) == ("status", {"job": 7})
    op, cmd = build_command(build_parser().parse_args(["ctl", "--rig", "r", "status"]))
    assert (op, cmd) == ("status", {})

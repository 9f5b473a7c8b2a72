"""The control plane's options, keys, command checks and Zenoh security settings (pure: no
zenoh, no shared memory).

- `ControlOptions`: `[control]` of a rig config. Off by default; when on, the relay serves
  queryables under `hil/<rig>/control/` (one per op, the op from the key) and forwards each
  command to the control process through the ring (`hil.telemetry.shm`).
- `relay_command(op, payload)`: what the relay checks before a command goes to the control
  process (a JSON object of at most MAX_COMMAND_BYTES, "id" a short string, no other "op"),
  and the refusals it answers itself (`refusal`).
- `session_config_json5(options, control)`: the Zenoh session config of `ZenohOptions`
  (hil.telemetry.zenoh_config: loopback, no scouting, no gossip) with Zenoh's own security:
  user/password authentication (`transport/auth/usrpwd`), TLS with client certificates
  (`transport/link/tls`, mTLS), and an access-control list (`access_control`) that denies by
  default and allows `hil/<rig>/control/*` queries to the named operators only, telemetry to
  every authenticated session. `router_security` gives `hil router` the same for many rigs.

Who checks what (docs/security.md): the ACL is enforced where the queries arrive, i.e. the
relay's session when it listens (peer mode), or the router when rigs and clients meet there
(the relay's session then is a client of the router and holds no ACL). Zenoh's Python API
gives a queryable no authenticated subject of a query (1.10.2: `Query.source_info` is what
the querier declares, absent by default; `Link.auth_identifier` names a TLS link's
certificate CN only, per link): the relay adds no "from" to the commands.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hil.telemetry.zenoh_config import (
    ZenohConfigError,
    ZenohOptions,
    build_config_json5,
    parse_endpoint,
    validate_rig_name,
)

__all__ = [
    "COMMAND_ANSWER_TIMEOUT_S",
    "MAX_COMMAND_BYTES",
    "MAX_ID_CHARS",
    "OPS",
    "ControlOptions",
    "RigAccess",
    "check_with_telemetry",
    "control_key",
    "control_keys",
    "refusal",
    "relay_command",
    "router_security",
    "session_config_json5",
]

OPS = ("status", "run", "gains", "hold", "resume", "stop", "estop", "shutdown")
MAX_COMMAND_BYTES = 3900  # a command's JSON (spec section 1); the ring's slot holds 4080
MAX_ID_CHARS = 64
COMMAND_ANSWER_TIMEOUT_S = 2.0  # the relay answers for the control process after this long
AUTH_CHOICES = ("none", "usrpwd", "mtls")
TELEMETRY_KEYS = ("telemetry", "events", "schema", "status")


def control_key(rig: str, op: str) -> str:
    """hil/<rig>/control/<op>."""
    return f"hil/{validate_rig_name(rig)}/control/{op}"


def control_keys(rig: str) -> dict[str, str]:
    """The key of every op of rig `rig`."""
    return {op: control_key(rig, op) for op in OPS}


def _opt(default: Any, help_: str, **extra: Any) -> Any:
    return field(default=default, metadata={"help": help_, **extra})


def _check_secret_file(name: str, value: str) -> None:
    """A file that holds a secret (passwords, a private key): it must exist and be readable
    by its owner only, as ssh demands of a private key (anyone who reads it can command)."""
    p = Path(value)
    try:
        st = p.stat()
    except OSError as exc:
        raise ZenohConfigError(f"{name}: {value}: cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ZenohConfigError(f"{name}: {value}: not a regular file")
    if st.st_mode & 0o077:
        raise ZenohConfigError(
            f"{name}: {value}: readable by other users (mode {stat.S_IMODE(st.st_mode):o}); it holds "
            f"a secret: chmod 600 {value}"
        )
    if not os.access(p, os.R_OK):
        raise ZenohConfigError(f"{name}: {value}: not readable by this user")


def _check_file(name: str, value: str) -> None:
    p = Path(value)
    if not p.is_file() or not os.access(p, os.R_OK):
        raise ZenohConfigError(f"{name}: {value}: no such readable file")


def _check_users_file(name: str, value: str) -> None:
    _check_secret_file(name, value)
    for i, line in enumerate(Path(value).read_text(errors="replace").splitlines(), 1):
        if line.strip() and (":" not in line or not line.split(":", 1)[0] or not line.split(":", 1)[1]):
            raise ZenohConfigError(f"{name}: {value} line {i}: expected 'user:password'")


def _check_name(name: str, value: str) -> None:
    if not value or any(c in value for c in ":\n\r\t ") or len(value) > 128:
        raise ZenohConfigError(
            f"{name}: {value!r}: a user name or certificate common name of 1-128 characters, "
            "without ':' or white space"
        )


@dataclass(frozen=True)
class ControlOptions:
    """[control]: the control plane of issue 21 and the Zenoh security of the rig's session.

    Off unless `enabled = true`. With `auth = "none"` only loopback endpoints are accepted:
    every user of this host can then command the rig. For a lab network, `auth = "usrpwd"`
    (Zenoh user/password: a dictionary file of `user:password` lines for the sessions that
    connect to this one, `user` + `password_file` for this one when it connects to a router)
    or `auth = "mtls"` (TLS with client certificates signed by `tls_ca`), `operators` naming
    the users (or certificate common names) allowed to command, and
    `allow_non_loopback = true`. Secret files must be readable by their owner only.
    """

    enabled: bool = _opt(
        False, "serve hil/<rig>/control/* (the relay), so that `hil ctl` can command the rig"
    )
    auth: Literal["none", "usrpwd", "mtls"] = _opt(
        "none",
        "none: loopback only, every user of this host may command; usrpwd: Zenoh user/password "
        "authentication; mtls: TLS with client certificates",
        choices=AUTH_CHOICES,
    )
    users_file: str = _opt(
        "", "usrpwd: the `user:password` lines of the sessions allowed to connect to this one (mode 600)"
    )
    user: str = _opt("", "usrpwd: this session's own user name when it connects (to a hil router)")
    password_file: str = _opt("", "usrpwd: the file holding this session's password (mode 600)")
    operators: tuple[str, ...] = _opt(
        (), "user names (usrpwd) or certificate common names (mtls) allowed to command the rig"
    )
    tls_ca: str = _opt("", "TLS: the CA certificate (PEM) that signed every peer's certificate")
    tls_cert: str = _opt("", "TLS: this session's certificate (PEM)")
    tls_key: str = _opt("", "TLS: this session's private key (PEM, mode 600)")
    allow_non_loopback: bool = _opt(
        False, "accept a control plane on non-loopback endpoints (needs auth = usrpwd or mtls)"
    )

    def __post_init__(self) -> None:
        for name in ("enabled", "allow_non_loopback"):
            if not isinstance(getattr(self, name), bool):
                raise ZenohConfigError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if self.auth not in AUTH_CHOICES:
            raise ZenohConfigError(f"auth: {self.auth!r} is not one of {', '.join(AUTH_CHOICES)}")
        if isinstance(self.operators, (list, str)):
            object.__setattr__(
                self,
                "operators",
                (self.operators,) if isinstance(self.operators, str) else tuple(self.operators),
            )
        for i, name in enumerate(self.operators):
            _check_name(f"operators[{i}]", name)
        for name in ("users_file", "user", "password_file", "tls_ca", "tls_cert", "tls_key"):
            if not isinstance(getattr(self, name), str):
                raise ZenohConfigError(f"{name}: expected a string, got {getattr(self, name)!r}")
        if self.auth == "none":
            given = [
                n for n in ("users_file", "user", "password_file", "tls_cert", "tls_key") if getattr(self, n)
            ]
            if given or self.operators:
                raise ZenohConfigError(
                    f"{', '.join(given or ['operators'])}: set with auth = 'none'; give auth = "
                    "'usrpwd' or 'mtls' to use them"
                )
            if self.allow_non_loopback:
                raise ZenohConfigError(
                    "allow_non_loopback: a control plane off loopback needs authentication: "
                    "auth = 'usrpwd' or 'mtls', and operators"
                )
        if self.auth == "usrpwd":
            if self.user:
                _check_name("user", self.user)
            if bool(self.user) != bool(self.password_file):
                raise ZenohConfigError("user, password_file: give both (this session's login) or neither")
        if self.auth == "mtls":
            missing = [n for n in ("tls_ca", "tls_cert", "tls_key") if not getattr(self, n)]
            if missing:
                raise ZenohConfigError(
                    f"{', '.join(missing)}: auth = 'mtls' needs the CA, this session's certificate "
                    "and its key"
                )
            if self.users_file or self.user or self.password_file:
                raise ZenohConfigError(
                    "users_file, user, password_file: for auth = 'usrpwd'; with 'mtls' the "
                    "certificates authenticate"
                )
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ZenohConfigError("tls_cert, tls_key: give both or neither")
        if self.users_file:
            _check_users_file("users_file", self.users_file)
        if self.password_file:
            _check_secret_file("password_file", self.password_file)
            if not read_password(self.password_file):
                raise ZenohConfigError(f"password_file: {self.password_file}: empty")
        if self.tls_key:
            _check_secret_file("tls_key", self.tls_key)
        for name in ("tls_ca", "tls_cert"):
            if getattr(self, name):
                _check_file(name, getattr(self, name))
        if self.enabled and self.auth != "none" and not self.operators:
            raise ZenohConfigError(
                "operators: with authentication on, name the users (or certificate common names) "
                "allowed to command; nobody else can"
            )

    @property
    def uses_tls(self) -> bool:
        return bool(self.tls_ca)


def read_password(path: str) -> str:
    """The first line of a password file, without its line end."""
    text = Path(path).read_text()
    return text.splitlines()[0] if text else ""


def check_with_telemetry(control: ControlOptions, telemetry: ZenohOptions) -> list[str]:
    """What `[control]` needs of `[telemetry]` (the rig config's cross checks), each message
    naming both keys."""
    problems: list[str] = []
    if control.enabled and not telemetry.enabled:
        problems.append(
            "control.enabled = true needs telemetry.enabled = true: the telemetry relay serves the "
            "control plane"
        )
    if control.enabled and not telemetry.relay:
        problems.append(
            "control.enabled = true with telemetry.relay = false: the control plane is served by the "
            "relay process only (never a Zenoh callback in the control process); set telemetry.relay = true"
        )
    eps = [("telemetry.listen", e) for e in telemetry.listen] + [
        ("telemetry.connect", e) for e in telemetry.connect
    ]
    parsed = [(key, parse_endpoint(e, key)) for key, e in eps]
    off_host = [f"{key} {ep}" for key, ep in parsed if not ep.is_loopback]
    if control.enabled and off_host and not control.allow_non_loopback:
        problems.append(
            f"control.enabled = true with {', '.join(off_host)} (not loopback): the control plane moves "
            "the robot; set control.allow_non_loopback = true with control.auth = 'usrpwd' or 'mtls' "
            "(docs/security.md)"
        )
    tls = [f"{key} {ep}" for key, ep in parsed if ep.proto in ("tls", "quic")]
    plain = [f"{key} {ep}" for key, ep in parsed if ep.proto not in ("tls", "quic")]
    if tls and not control.tls_ca:
        problems.append(
            f"{', '.join(tls)}: a TLS endpoint needs control.tls_ca (and control.tls_cert/tls_key)"
        )
    if control.auth == "mtls" and plain:
        problems.append(
            f"control.auth = 'mtls' with {', '.join(plain)}: client certificates need tls/ endpoints "
            "(e.g. tls/127.0.0.1:7448)"
        )
    if telemetry.listen and control.uses_tls and tls and not control.tls_cert:
        problems.append("telemetry.listen on tls/: the listener needs control.tls_cert and control.tls_key")
    if control.auth != "none" and telemetry.mode == "peer" and telemetry.listen and telemetry.connect:
        problems.append(
            "telemetry.listen and telemetry.connect both set with control.auth: the access control is "
            "either this session's (listen: clients connect to the rig) or a hil router's (connect); give one"
        )
    if control.auth == "usrpwd" and telemetry.listen and not control.users_file:
        problems.append(
            "control.auth = 'usrpwd' with telemetry.listen: control.users_file lists who may connect"
        )
    if control.auth == "usrpwd" and telemetry.connect and not control.user:
        problems.append(
            "control.auth = 'usrpwd' with telemetry.connect: control.user and control.password_file "
            "log this rig in to the router"
        )
    return problems


# ----------------------------------------------------------------------------- commands
def refusal(op: str, error: str, command_id: Any = None) -> bytes:
    """A reply that refuses a command before it reaches the control process (cycle: null)."""
    doc: dict[str, Any] = {"ok": False, "op": op}
    if command_id is not None:
        doc["id"] = command_id
    doc.update(cycle=None, error=error)
    return json.dumps(doc).encode("utf-8")


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def relay_command(op: str, payload: bytes) -> tuple[bytes | None, bytes | None, str | None]:
    """(command, None, id): the command JSON the control process gets ({...the payload's keys,
    "op": op}) and its "id" (None without one); or (None, refusal, id) for a payload the relay
    refuses itself: not UTF-8 JSON, not an object, longer than MAX_COMMAND_BYTES, an "op"
    other than the key's, an "id" that is not a string of at most MAX_ID_CHARS, an unknown op.
    An empty payload is the command with no arguments."""
    if op not in OPS:
        return None, refusal(op, f"unknown op {op!r}: one of {', '.join(OPS)}"), None
    if len(payload) > MAX_COMMAND_BYTES:
        return None, refusal(op, f"command of {len(payload)} bytes: at most {MAX_COMMAND_BYTES}"), None
    doc: Any = {}
    if payload.strip():
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as exc:
            return None, refusal(op, f"the command is not UTF-8 text (byte {exc.start})"), None
        try:
            doc = json.loads(text, parse_constant=_no_constant)
        except (ValueError, RecursionError) as exc:
            return None, refusal(op, f"the command is not JSON: {str(exc)[:120]}"), None
    if not isinstance(doc, dict):
        return None, refusal(op, f"the command must be a JSON object, not {type(doc).__name__}"), None
    command_id = doc.get("id")
    if command_id is not None and (not isinstance(command_id, str) or len(command_id) > MAX_ID_CHARS):
        return None, refusal(op, f"id: a string of at most {MAX_ID_CHARS} characters"), None
    if "op" in doc and doc["op"] != op:
        return None, refusal(op, f"op {doc['op']!r} sent to the key of op {op!r}", command_id), command_id
    out = json.dumps({**doc, "op": op}, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    if len(out) > MAX_COMMAND_BYTES + 16:  # the "op" added: the ring's slot holds 4080 bytes
        refused = refusal(op, f"command of {len(out)} bytes: at most {MAX_COMMAND_BYTES}", command_id)
        return None, refused, command_id
    return out, None, command_id


# ----------------------------------------------------------------------------- Zenoh security
def _rule(rule_id: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "messages": messages, "flows": flows, "key_exprs": keys}


def _subject(subject_id: str, auth: str, names: tuple[str, ...]) -> dict[str, Any]:
    if not names:
        return {"id": subject_id}  # matches every (authenticated) session
    return {"id": subject_id, ("usernames" if auth == "usrpwd" else "cert_common_names"): list(names)}


@dataclass(frozen=True)
class RigAccess:
    """One rig as a router sees it: the identities its relay logs in with (user names or
    certificate common names) and the operators allowed to command it."""

    rig: str
    subjects: tuple[str, ...]
    operators: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        validate_rig_name(self.rig)
        if not self.subjects:
            raise ZenohConfigError(
                f"rig {self.rig}: name the user (or certificate CN) its relay logs in with"
            )
        for i, name in enumerate((*self.subjects, *self.operators)):
            _check_name(f"rig {self.rig} identity [{i}]", name)


def _rig_rules(
    rig: str, auth: str, operators: tuple[str, ...], relay_subjects: tuple[str, ...] | None
) -> tuple[list, list, list]:
    """(rules, subjects, policies) for one rig, allow rules under a default deny.
    `relay_subjects` None: this session is the rig's own (the relay listening: its egress
    carries telemetry and replies out, its ingress brings subscriptions and queries in);
    else a router between the rig's relay (those identities) and everyone else."""
    base = f"hil/{rig}"
    data_keys = [f"{base}/{k}" for k in ("telemetry", "events", "schema")]
    query_keys = [f"{base}/status", f"{base}/schema"]
    ctl_keys = [f"{base}/control/*"]
    rules = [
        # readers: subscribe to the data, query status and schema; never put on those keys
        _rule(f"{rig}-read-in", ["declare_subscriber", "query"], ["ingress"], data_keys + query_keys),
        _rule(f"{rig}-read-out", ["put", "reply", "declare_queryable"], ["egress"], data_keys + query_keys),
    ]
    subjects = [_subject(f"{rig}-anyone", auth, ())]
    policies = [
        {
            "id": f"{rig}-readers",
            "rules": [f"{rig}-read-in", f"{rig}-read-out"],
            "subjects": [f"{rig}-anyone"],
        }
    ]
    if operators:  # never an empty subject here: it would match every session
        rules += [
            _rule(f"{rig}-command-in", ["query"], ["ingress"], ctl_keys),
            _rule(f"{rig}-command-out", ["reply", "declare_queryable"], ["egress"], ctl_keys),
        ]
        subjects.append(_subject(f"{rig}-operators", auth, operators))
        policies.append(
            {
                "id": f"{rig}-commanders",
                "rules": [f"{rig}-command-in", f"{rig}-command-out"],
                "subjects": [f"{rig}-operators"],
            }
        )
    if relay_subjects:
        # the rig's relay, at the router: it publishes and serves; the router forwards queries to it
        serve = data_keys + query_keys + ctl_keys
        rules += [
            _rule(f"{rig}-serve-in", ["put", "reply", "declare_queryable"], ["ingress"], serve),
            _rule(f"{rig}-serve-out", ["query", "declare_subscriber"], ["egress"], serve),
        ]
        subjects.append(_subject(f"{rig}-relay", auth, relay_subjects))
        policies.append(
            {
                "id": f"{rig}-relay",
                "rules": [f"{rig}-serve-in", f"{rig}-serve-out"],
                "subjects": [f"{rig}-relay"],
            }
        )
    return rules, subjects, policies


def _access_control(
    auth: str, rigs: list[tuple[str, tuple[str, ...], tuple[str, ...] | None]]
) -> dict[str, Any]:
    rules: list = []
    subjects: list = []
    policies: list = []
    for rig, operators, relay_subjects in rigs:
        r, s, p = _rig_rules(rig, auth, operators, relay_subjects)
        rules += r
        subjects += s
        policies += p
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _security(doc: dict[str, Any], control: ControlOptions, listening: bool, connecting: bool) -> None:
    transport = doc.setdefault("transport", {})
    if control.auth == "usrpwd":
        usrpwd: dict[str, Any] = {}
        if listening and control.users_file:
            usrpwd["dictionary_file"] = str(Path(control.users_file).resolve())
        if connecting and control.user:
            usrpwd.update(user=control.user, password=read_password(control.password_file))
        transport["auth"] = {"usrpwd": usrpwd}
    if control.uses_tls:
        tls: dict[str, Any] = {"root_ca_certificate": str(Path(control.tls_ca).resolve())}
        if control.tls_cert:
            cert, key = str(Path(control.tls_cert).resolve()), str(Path(control.tls_key).resolve())
            if listening:
                tls.update(listen_certificate=cert, listen_private_key=key)
            if connecting:
                tls.update(connect_certificate=cert, connect_private_key=key)
        tls["enable_mtls"] = control.auth == "mtls"
        transport.setdefault("link", {})["tls"] = tls


def session_config_json5(options: ZenohOptions, control: ControlOptions | None = None) -> str:
    """The session config of `options` (build_config_json5) with `control`'s security: its
    authentication, TLS, and, when this session listens with authentication on, the access
    control of its rig (default deny; telemetry to every authenticated session, the control
    keys to the operators)."""
    doc = json.loads(build_config_json5(options))
    if control is None:
        return json.dumps(doc)
    listening, connecting = bool(options.listen), bool(options.connect)
    _security(doc, control, listening, connecting)
    if control.auth != "none" and listening:
        doc["access_control"] = _access_control(control.auth, [(options.rig, control.operators, None)])
    return json.dumps(doc)


def client_config_json5(
    endpoint: str,
    *,
    allow_non_loopback: bool = False,
    user: str | None = None,
    password: str | None = None,
    password_file: str | None = None,
    ca: str | None = None,
    cert: str | None = None,
    key: str | None = None,
) -> str:
    """A client session to `endpoint` (`hil ctl`, the tests) that logs in with a Zenoh user
    and password (given, or the first line of `password_file`, mode 600), or with a TLS client
    certificate (`cert`, `key`, signed by `ca`). ZenohConfigError for what does not fit."""
    ep = parse_endpoint(endpoint, "connect")
    if not ep.is_loopback and not allow_non_loopback:
        raise ZenohConfigError(
            f"connect {endpoint}: not a loopback address; allow it explicitly (--allow-non-loopback) "
            "and authenticate"
        )
    if (password is not None or password_file) and not user:
        raise ZenohConfigError("a password needs a user (--user)")
    if password is not None and password_file:
        raise ZenohConfigError("give the password or its file, not both")
    if user:
        _check_name("user", user)
        if password is None and not password_file:
            raise ZenohConfigError(f"user {user!r}: give its password file (--password-file)")
        if password_file:
            _check_secret_file("password_file", password_file)
            password = read_password(password_file)
    if (cert or key) and not (cert and key and ca):
        raise ZenohConfigError("a client certificate needs --cert, --key and --ca")
    if cert and user:
        raise ZenohConfigError("give a user/password or a client certificate, not both")
    if ep.proto in ("tls", "quic") and not ca:
        raise ZenohConfigError(f"connect {endpoint}: a TLS endpoint needs the CA certificate (--ca)")
    if ca and ep.proto not in ("tls", "quic"):
        raise ZenohConfigError(f"--ca with connect {endpoint}: TLS needs a tls/ endpoint")
    if allow_non_loopback and not (user or cert):
        raise ZenohConfigError("a control plane off loopback needs credentials (a user or a certificate)")
    options = ZenohOptions(
        mode="client", listen=(), connect=(str(ep),), allow_non_loopback=allow_non_loopback
    )
    doc = json.loads(build_config_json5(options))
    transport = doc.setdefault("transport", {})
    if user:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    if ca:
        _check_file("ca", ca)
        tls: dict[str, Any] = {"root_ca_certificate": str(Path(ca).resolve()), "enable_mtls": bool(cert)}
        if cert:
            _check_file("cert", cert)
            _check_secret_file("key", key or "")
            tls.update(
                connect_certificate=str(Path(cert).resolve()),
                connect_private_key=str(Path(key or "").resolve()),
            )
        transport.setdefault("link", {})["tls"] = tls
    return json.dumps(doc)


def router_security(config_json: str, control: ControlOptions, rigs: list[RigAccess]) -> str:
    """A router's config (JSON text) with `control`'s authentication and TLS for its listeners,
    and the access control of every rig in `rigs` (default deny: a rig's relay may serve only
    its own keys, its operators only may command it, every authenticated session may read)."""
    if control.auth == "none":
        if rigs:
            raise ZenohConfigError(
                "--allow-rig/--operator: access control needs authentication (usrpwd or mtls)"
            )
        return config_json
    doc = json.loads(config_json)
    _security(doc, control, listening=True, connecting=bool(doc.get("connect", {}).get("endpoints")))
    doc["access_control"] = _access_control(control.auth, [(a.rig, a.operators, a.subjects) for a in rigs])
    return json.dumps(doc)

"""Credentials made at test time: a Zenoh user/password dictionary and password files (mode
600), and a small PKI (a CA, certificates with a chosen common name for 127.0.0.1) made with
the openssl command line (no Python crypto package in the environment)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest


def secret(path: Path, text: str) -> Path:
    """A file only its owner reads (the control options refuse anything looser)."""
    path.write_text(text)
    os.chmod(path, 0o600)
    return path


def users(folder: Path, accounts: dict[str, str]) -> tuple[Path, dict[str, Path]]:
    """(the dictionary file of `accounts`, {user: its password file})."""
    folder.mkdir(parents=True, exist_ok=True)
    dictionary = secret(folder / "users.txt", "".join(f"{u}:{p}\n" for u, p in accounts.items()))
    return dictionary, {u: secret(folder / f"{u}.pw", p + "\n") for u, p in accounts.items()}


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


def pki(folder: Path, names: list[str]) -> dict[str, tuple[Path, Path]]:
    """A CA (folder/ca.pem) and, per common name, (certificate, key) signed by it, valid for
    127.0.0.1 and localhost. Skips the test where openssl is missing."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make test certificates")
    folder.mkdir(parents=True, exist_ok=True)
    ca_key, ca = folder / "ca.key", folder / "ca.pem"
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl(
        "req", "-x509", *ec, "-keyout", str(ca_key), "-out", str(ca), "-days", "2", "-subj", "/CN=hil-test-ca"
    )
    ext = folder / "ext.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    out = {}
    for name in names:
        key, csr, cert = folder / f"{name}.key", folder / f"{name}.csr", folder / f"{name}.pem"
        _openssl("req", *ec, "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        _openssl(
            "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
            "-out", str(cert), "-days", "2", "-extfile", str(ext),
        )  # fmt: skip
        os.chmod(key, 0o600)
        out[name] = (cert, key)
    return out

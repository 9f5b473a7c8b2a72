"""The decoder example of docs/telemetry.md, run as written against a live publisher."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dashboards.telemetry_decode import HEADER, parse_schema
from hil.data.record import CYCLE_DTYPE, RECORD_SCHEMA_VERSION, schema_json
from hil.ports import free_tcp_port
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.wire import pack_header
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import synthetic_run

pytestmark = pytest.mark.timeout(60)
DOC = Path(__file__).resolve().parents[2] / "docs" / "telemetry.md"


def example_code() -> str:
    text = DOC.read_text()
    section = text[text.index("## Decoder example") :]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "no python block under 'Decoder example'"
    return m.group(1)


def test_example_is_about_ten_lines_and_uses_no_code_of_ours():
    code = example_code()
    assert len(code.strip().splitlines()) <= 11
    assert "hil" not in re.sub(r'"hil/delta/\w+"', "", code) and "dashboards" not in code


def test_documented_golden_bytes_and_schema_match_the_code():
    text = DOC.read_text()
    golden = re.search(r"`((?:[0-9a-f]+ ){6}[0-9a-f]+)` \(hex\)", text).group(1)
    assert bytes.fromhex(golden.replace(" ", "")) == pack_header(
        RECORD_SCHEMA_VERSION, CYCLE_DTYPE.itemsize, 20, 7, 140
    )
    assert HEADER.format == "<4sHHIIQq" and "`<4sHHIIQq`" in text
    assert f'"itemsize": {CYCLE_DTYPE.itemsize}' in text
    assert parse_schema(schema_json()).dtype == CYCLE_DTYPE
    for name in CYCLE_DTYPE.names:  # every field is in the table
        assert f"`{name}`" in text, name


def test_decoder_example_runs_against_a_live_publisher():
    port = free_tcp_port()
    code = example_code().replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{port}")
    code = code.replace("hil/delta/", "hil/doc1/")
    pub = TelemetryPublisher.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "doc1")
    assert pub.enabled, pub.off_reason
    rec = synthetic_run(3000, seed=9)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        k = 0
        t_end = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < t_end:
            pub.poll(dict)  # answers the example's schema query
            if pub.has_subscribers() and k < len(rec):
                for _ in range(20):
                    pub.publish_cycle(rec, k)
                    k += 1
            time.sleep(0.02)
        out, err = proc.communicate(timeout=10)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    lines = [ln.split() for ln in out.strip().splitlines()]
    assert len(lines) == 5
    seqs = [int(ln[0]) for ln in lines]
    assert seqs == list(range(seqs[0], seqs[0] + 5))
    for ln in lines:
        seq, k0 = int(ln[0]), int(ln[1])
        assert k0 == seq * 20
        last = rec[k0 + 19]
        assert float(ln[2]) == pytest.approx(last["t_s"])
        np.testing.assert_allclose([float(v) for v in ln[3:6]], np.degrees(last["e1"]), rtol=1e-12)

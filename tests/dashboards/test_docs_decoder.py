"""The decoder example of docs/telemetry.md, run as written against a live publisher."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dashboards.telemetry_decode import HEADER, parse_schema
from hil.data.record import BASE_NAMES, RECORD_SCHEMA_VERSION, cycle_dtype, schema_json
from hil.ports import free_tcp_port
from hil.telemetry.wire import pack_header
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import LAW, open_publisher, synthetic_run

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
    n_gains = len(LAW["gains"])
    dtype = cycle_dtype(len(LAW["diagnostics"]), n_gains)  # the documented example: a TVF-RISE run
    golden = re.search(r"`((?:[0-9a-f]+ ){6}[0-9a-f]+)` \(hex\)", text).group(1)
    assert bytes.fromhex(golden.replace(" ", "")) == pack_header(
        RECORD_SCHEMA_VERSION, dtype.itemsize, 20, 7, 140
    )
    assert HEADER.format == "<4sHHIIQq" and "`<4sHHIIQq`" in text
    assert f'"version": {RECORD_SCHEMA_VERSION}' in text
    assert (
        f'"itemsize": {dtype.itemsize}' in text and f'["diag", "<f8", [{len(LAW["diagnostics"])}, 3]]' in text
    )
    assert f'["gains", "<f8", [{n_gains}]]' in text
    # the documented row sizes: 361 + 24 (n - 1) + 8 (g - 1) for n, g >= 1, 361 for neither
    assert cycle_dtype(0).itemsize == 361 and all(
        cycle_dtype(n, g).itemsize == 361 + 24 * (n - 1) + 8 * (g - 1)
        for n in range(1, 9)
        for g in range(1, 17)
    )
    assert cycle_dtype(8, 16).itemsize == 649 and "649 bytes" in text
    doc = json.loads(schema_json(dtype, LAW))
    schema = parse_schema(json.dumps(doc))
    assert schema.dtype == dtype and schema.law["name"] == LAW["name"]
    assert schema.diagnostics == LAW["diagnostics"]
    for key in ("name", "unit", "help", "role", "against"):  # every key of a diagnostic is told
        assert f'"{key}":' in text and f"`{key}`" in text
    first = LAW["diagnostics"][0]
    assert f'{{"name": "{first["name"]}", "unit": "{first["unit"]}"' in text
    for name in (*BASE_NAMES, "diag", "diagnostics", "law", "units"):  # every field is described
        assert f"`{name}`" in text, name


def test_decoder_example_runs_against_a_live_publisher():
    port = free_tcp_port()
    code = example_code().replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{port}")
    code = code.replace("hil/delta/", "hil/doc1/")
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "doc1")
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

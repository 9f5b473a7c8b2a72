"""hil.telemetry (wire, shm, publisher, relay) with real Zenoh sessions on 127.0.0.1 (random
free ports).

A second session in this process plays the subscriber (ring/fifo channels, no callbacks).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.control.laws import make_law
from hil.data.record import RECORD_SCHEMA_VERSION, allocate, cycle_dtype, dtype_from_json, schema_json
from hil.ports import free_tcp_port
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.shm import RELAY_SLOTS, Ring
from hil.telemetry.wire import ENCODING_TELEMETRY, HEADER, keys_for, pack_header, unpack_header
from hil.telemetry.zenoh_config import ZenohOptions, build_config_json5

pytestmark = pytest.mark.timeout(60)

# The runs here are a TVF-RISE law's: its record (4 diagnostics) and the schema it publishes.
LAW = make_law("tvf_rise").declaration()
CYCLE_DTYPE = cycle_dtype(len(LAW["diagnostics"]))
SCHEMA = schema_json(CYCLE_DTYPE, LAW)


def open_pub(options: ZenohOptions, rig: str) -> TelemetryPublisher:
    """A publisher of the law's records (its schema: the dtype and the law's declaration)."""
    return TelemetryPublisher.open(options, rig, schema=SCHEMA)


def client_session(port: int):
    opts = ZenohOptions.client_of(f"tcp/127.0.0.1:{port}")
    # the config comes from hil.telemetry.zenoh_config: multicast scouting and gossip off, loopback endpoints
    return zenoh.open(zenoh.Config.from_json5(build_config_json5(opts)))


def make_record(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rec = allocate(n, len(LAW["diagnostics"]))
    rec["cycle"] = np.arange(n)
    rec["t_s"] = np.arange(n) * 1e-3
    for name in CYCLE_DTYPE.names:
        if CYCLE_DTYPE[name].base == np.float64 and name not in ("t_s",):
            rec[name] = rng.normal(size=rec[name].shape)
    rec["statusword"] = 0x1237
    rec["fresh_mask"] = 7
    return rec


def wait_until(cond, timeout: float, pub: TelemetryPublisher | None = None) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pub is not None:
            pub.poll(dict)
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def linked(pub: TelemetryPublisher) -> bool:
    return pub.stats()["links"] > 0


def drain(sub) -> list:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(s)
    return out


@pytest.fixture(params=[True, False], ids=["relay", "in-process"])
def peer_pub(request):
    port = free_tcp_port()
    pub = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), relay=request.param), "t1")
    assert pub.enabled, pub.off_reason
    assert pub.stats()["relay"] is request.param
    assert (pub.ring_path is not None) is request.param
    yield pub, port
    pub.close()


# ---------------------------------------------------------------------------- wire format
def test_header_golden_bytes():
    raw = pack_header(1, 413, 20, 7, 140)
    assert raw == bytes.fromhex("44485442010001009d0100001400000007000000000000008c00000000000000")
    assert HEADER.size == 32
    assert unpack_header(raw) == {"schema_version": 1, "itemsize": 413, "rows": 20, "seq": 7, "first_k": 140}
    with pytest.raises(ValueError, match="magic"):
        unpack_header(b"XXXX" + raw[4:])
    with pytest.raises(ValueError, match="32"):
        unpack_header(raw[:-1])


def test_dashboard_decoder_agrees_with_publisher_header():
    from dashboards.telemetry_decode import parse_header

    assert parse_header(pack_header(RECORD_SCHEMA_VERSION, 413, 5, 99, -3)) == (
        RECORD_SCHEMA_VERSION,
        413,
        5,
        99,
        -3,
    )


def test_keys():
    assert keys_for("r") == {
        "telemetry": "hil/r/telemetry",
        "schema": "hil/r/schema",
        "events": "hil/r/events",
        "status": "hil/r/status",
    }


def test_only_the_link_and_the_relay_import_zenoh():
    code = (
        "import sys\n"
        "import hil.telemetry.wire, hil.telemetry.shm, hil.telemetry.publisher\n"
        "print('zenoh' in sys.modules)\n"
        "import hil.telemetry.relay\n"
        "print('zenoh' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=30)
    assert out.stdout.split() == ["False", "True"]


def test_relay_command_line_says_its_usage():
    out = subprocess.run(
        [sys.executable, "-m", "hil.telemetry.relay", "only-one-argument"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    assert "usage: python -m hil.telemetry.relay SHM_PATH OPTIONS_JSON SCHEMA_JSON" in out.stderr


# ---------------------------------------------------------------------------- the ring
@pytest.fixture
def ring_pair():
    """The control process's ring and the relay's view of the same file (one process)."""
    writer = Ring.create_temp("ring", CYCLE_DTYPE.itemsize, 8)
    reader = Ring.attach(writer.path, CYCLE_DTYPE.itemsize, 8)
    yield writer, reader
    reader.close()
    writer.unlink()
    writer.close()


def test_ring_batch_slot_is_read_only_while_it_holds_that_batch(ring_pair):
    writer, reader = ring_pair
    rec = make_record(8)
    assert reader.read_batch(0) is None  # nothing written yet
    hdr = writer.slot_hdr[0]  # the publisher's inline write of batch 0
    hdr[0] = -1
    writer.slot_rows[0][:5] = rec.view((np.void, CYCLE_DTYPE.itemsize))[:5]
    hdr[1], hdr[2] = 5, 100
    assert reader.read_batch(0) is None  # invalid while rewritten
    hdr[0] = 0
    rows, first_k, payload = reader.read_batch(0)
    assert (rows, first_k) == (5, 100)
    assert payload == rec[:5].tobytes()
    hdr[0] = RELAY_SLOTS  # the same slot, one lap later: batch 0 is gone
    assert reader.read_batch(0) is None


def test_ring_events_and_status_replies(ring_pair):
    writer, reader = ring_pair
    writer.write_event(0, b'{"kind": "state"}')
    writer.write_event(1, b'{"kind": "end"}')
    assert reader.read_event(0) == b'{"kind": "state"}'
    assert reader.read_event(1) == b'{"kind": "end"}'
    assert reader.read_event(2) is None
    reader.request_status(7)
    assert reader.reply_to(7) is None  # not answered yet
    writer.write_reply(7, b'{"state": "track"}', is_error=False)
    assert reader.reply_to(7) == ('{"state": "track"}', None)
    writer.write_reply(8, b"status provider failed: x", is_error=True)
    assert reader.reply_to(8) == (None, "status provider failed: x")
    assert reader.relay_counters()["status_queries"] == 0


def test_ring_refuses_a_file_that_is_not_one(ring_pair):
    writer, _ = ring_pair
    with pytest.raises(ValueError, match="bytes, expected"):
        Ring.attach(writer.path, CYCLE_DTYPE.itemsize, 9)  # another layout
    writer.ctrl[0] = 0  # the magic word
    with pytest.raises(ValueError, match="not a telemetry relay file"):
        Ring.attach(writer.path, CYCLE_DTYPE.itemsize, 8)


# ---------------------------------------------------------------------------- data path
def test_batches_equal_the_rows_with_no_gap(peer_pub):
    pub, port = peer_pub
    n = 1010  # 50 full batches and a partial one sent at close
    rec = make_record(n)
    with client_session(port) as s:
        sub = s.declare_subscriber(pub.keys["telemetry"], zenoh.handlers.FifoChannel(1000))
        assert wait_until(pub.has_subscribers, 5.0)
        for k in range(n):
            pub.publish_cycle(rec, k)
            if k % 20 == 19:
                # A batch every 5 ms, 4x the pace of the 1 kHz loop (one per 20 ms). With
                # 10 batches at once (the test before), zenoh's DROP congestion control lost
                # a batch now and then on a busy machine (1 run in 6): not what a loop does.
                time.sleep(0.005)
        assert pub.batches_sent == 50 and pub.rows_sent == 1000
        pub.flush()  # the last 10 rows
        got = []
        assert wait_until(lambda: (got.extend(drain(sub)) or True) and len(got) >= 51, 5.0)
    heads = [unpack_header(smp.attachment.to_bytes()) for smp in got]
    assert [h["seq"] for h in heads] == list(range(51))
    assert [h["first_k"] for h in heads] == list(range(0, 1001, 20))
    assert [h["rows"] for h in heads] == [20] * 50 + [10]
    assert all(h["itemsize"] == CYCLE_DTYPE.itemsize for h in heads)
    assert str(got[0].encoding) == ENCODING_TELEMETRY
    rows = np.concatenate([np.frombuffer(smp.payload.to_bytes(), dtype=CYCLE_DTYPE) for smp in got])
    assert rows.tobytes() == rec.tobytes()
    assert pub.failed_puts == 0


def test_only_a_completed_batch_copies(peer_pub):
    pub, port = peer_pub
    rec = make_record(40)
    with client_session(port) as s:
        sub = s.declare_subscriber(pub.keys["telemetry"], zenoh.handlers.FifoChannel(100))
        assert wait_until(pub.has_subscribers, 5.0)
        for k in range(19):
            pub.publish_cycle(rec, k)
        assert pub.seq == 0  # nothing sent yet
        rec["e1"][:19] = 123.0  # rows changed after their publish_cycle call...
        pub.publish_cycle(rec, 19)
        assert pub.seq == 1
        rec["e1"][:20] = -1.0  # ...and after the batch was handed over
        got = []
        assert wait_until(lambda: (got.extend(drain(sub)) or True) and len(got) >= 1, 5.0)
    rows = np.frombuffer(got[0].payload.to_bytes(), dtype=CYCLE_DTYPE)
    assert np.all(rows["e1"][:19] == 123.0)  # copied when the batch completed, not before
    assert not np.any(rows["e1"] == -1.0)  # and not read again after


@pytest.mark.parametrize("relay", [True, False], ids=["relay", "in-process"])
def test_ring_buffer_record_and_restart(relay):
    port = free_tcp_port()
    opts = ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), batch_cycles=4, relay=relay)
    pub = open_pub(opts, "t2")
    ring = make_record(10)  # a 10-row ring: k indexes it mod 10
    try:
        with client_session(port) as s:
            sub = s.declare_subscriber(pub.keys["telemetry"], zenoh.handlers.FifoChannel(100))
            assert wait_until(pub.has_subscribers, 5.0)
            for k in range(12):  # batches k 0-3, 4-7, 8-11 (wraps: rows 8, 9, 0, 1)
                ring["cycle"][k % 10] = k
                pub.publish_cycle(ring, k)
            for k in range(4):  # the loop restarts its numbering: a new stream at k = 0
                pub.publish_cycle(ring, k)
            got = []
            assert wait_until(lambda: (got.extend(drain(sub)) or True) and len(got) >= 4, 5.0)
    finally:
        pub.close()
    cycles = [np.frombuffer(g.payload.to_bytes(), dtype=CYCLE_DTYPE)["cycle"].tolist() for g in got]
    assert cycles[:3] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    assert [unpack_header(g.attachment.to_bytes())["first_k"] for g in got] == [0, 4, 8, 0]


def test_schema_is_put_at_open_and_queryable_later():
    port = free_tcp_port()
    # a subscriber that is there before the rig starts gets the put at open
    opts = ZenohOptions(mode="peer", listen=(), connect=(f"tcp/127.0.0.1:{port}",))
    early = zenoh.open(zenoh.Config.from_json5(build_config_json5(opts)))
    try:
        sub = early.declare_subscriber(keys_for("t3")["schema"], zenoh.handlers.FifoChannel(8))
        pub = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "t3")
        try:
            got = []
            # the early peer connects within its retry period; the put at open may come
            # before the link is up, so also ask the queryable, as the dashboard does
            assert wait_until(lambda: linked(pub), 10.0)
            late = early.get(pub.keys["schema"], zenoh.handlers.FifoChannel(4), timeout=5.0)
            reply = None

            def answered() -> bool:
                nonlocal reply
                got.extend(drain(sub))
                reply = reply or late.try_recv()
                return reply is not None

            assert wait_until(answered, 5.0, pub)
            text = reply.ok.payload.to_string()
            assert text == SCHEMA
            assert dtype_from_json(text) == CYCLE_DTYPE
            assert json.loads(text)["version"] == RECORD_SCHEMA_VERSION
        finally:
            pub.close()
    finally:
        early.close()


@pytest.mark.parametrize("relay", [True, False], ids=["relay", "in-process"])
def test_schema_carries_the_laws_declaration(relay):
    """What the dashboard builds its panels from: the law's name, gains and diagnostics
    (name, unit, help, role, against), whichever process owns the Zenoh session."""
    port = free_tcp_port()
    pub = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), relay=relay), "t8")
    try:
        assert pub.enabled, pub.off_reason
        with client_session(port) as s:
            reply = None

            def answered() -> bool:  # in process the publisher answers from poll(), between cycles
                nonlocal reply
                reply = reply or query.try_recv()
                return reply is not None

            query = s.get(pub.keys["schema"], zenoh.handlers.FifoChannel(4), timeout=10.0)
            assert wait_until(answered, 15.0, pub)
            doc = json.loads(reply.ok.payload.to_string())
    finally:
        pub.close()
    assert doc["diagnostics"] == LAW["diagnostics"]
    assert [d["name"] for d in doc["diagnostics"]] == ["e2", "int_e2", "gain_ks", "gain_alpha"]
    assert {d["name"]: d["against"] for d in doc["diagnostics"] if d["role"] == "gain"} == {
        "gain_ks": "e2",
        "gain_alpha": "int_e2",
    }
    assert doc["law"]["name"] == "tvf_rise" and doc["law"]["gains_in_force"] == LAW["gains_in_force"]
    assert dtype_from_json(doc)["diag"].shape == (4, 3)


def test_a_publisher_without_a_law_publishes_the_record_of_no_law():
    pub = TelemetryPublisher.open(ZenohOptions(enabled=False), "t9")
    assert pub.dtype == cycle_dtype(0)  # one row of NaN for diagnostics, none declared
    assert json.loads(schema_json(pub.dtype))["diagnostics"] == []


def test_schema_put_reaches_a_subscriber_connected_before_open():
    port = free_tcp_port()
    # the subscriber listens, the rig connects to it: the link exists before the put
    lst = ZenohOptions(mode="peer", listen=(f"tcp/127.0.0.1:{port}",))
    s = zenoh.open(zenoh.Config.from_json5(build_config_json5(lst)))
    try:
        sub = s.declare_subscriber(keys_for("t4")["schema"], zenoh.handlers.FifoChannel(8))
        pub = open_pub(ZenohOptions(listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "t4")
        try:
            got = []
            assert wait_until(lambda: (got.extend(drain(sub)) or True) and len(got) > 0, 5.0, pub)
            assert dtype_from_json(got[0].payload.to_string()) == CYCLE_DTYPE
        finally:
            pub.close()
    finally:
        s.close()


def test_status_answered_while_publishing(peer_pub):
    pub, port = peer_pub
    calls = {"n": 0}
    cycle = {"k": -1}  # the loop's own count, as its status provider reports it

    def provider() -> dict:
        calls["n"] += 1
        return {"state": "track", "cycle": cycle["k"], "rmse_x_mm": float("nan"), "q": np.zeros(3)}

    rec = make_record(3000)
    with client_session(port) as s:
        assert wait_until(lambda: linked(pub), 5.0)
        replies = None
        answer = None
        nxt = time.perf_counter()
        for k in range(3000):  # 3 s at 1 kHz, polling every cycle as the loop does
            nxt += 1e-3
            while time.perf_counter() < nxt:
                pass
            pub.publish_cycle(rec, k)
            cycle["k"] = k
            pub.poll(provider)
            if k == 500:
                replies = s.get(pub.keys["status"], zenoh.handlers.FifoChannel(4), timeout=3.0)
            if replies is not None and answer is None:
                answer = replies.try_recv()
            if answer is not None and k > 700:
                break
        assert answer is not None and answer.ok is not None, "status not answered during the run"
    doc = json.loads(answer.ok.payload.to_string())
    assert doc["state"] == "track"
    assert 500 <= doc["cycle"] < 3000
    assert doc["rmse_x_mm"] is None  # NaN is not JSON: sent as null
    assert doc["q"] == [0.0, 0.0, 0.0]
    assert doc["rig"] == "t1"
    assert doc["telemetry"]["enabled"] is True
    assert doc["telemetry"]["batches_sent"] >= 25
    assert calls["n"] == 1  # the provider runs only when a query waits


def test_broken_status_provider_does_not_stop_the_loop(peer_pub):
    pub, port = peer_pub

    def provider() -> dict:
        raise RuntimeError("drive 2 offline")

    with client_session(port) as s:
        assert wait_until(lambda: linked(pub), 5.0)
        replies = s.get(pub.keys["status"], zenoh.handlers.FifoChannel(4), timeout=3.0)
        r = None

        def got() -> bool:
            nonlocal r
            pub.poll(provider)
            r = r or replies.try_recv()
            return r is not None

        assert wait_until(got, 5.0)
    assert r.err is not None
    assert "drive 2 offline" in r.err.payload.to_string()
    assert pub.status_errors == 1


def test_events(peer_pub):
    pub, port = peer_pub
    rec = make_record(40)
    with client_session(port) as s:
        sub = s.declare_subscriber(pub.keys["events"], zenoh.handlers.FifoChannel(16))
        assert wait_until(lambda: linked(pub), 5.0)
        time.sleep(0.2)  # the events subscriber's declaration reaches the publisher
        for k in range(40):
            pub.publish_cycle(rec, k)
        pub.event("state", state="track")
        pub.event("safety", reason="torque_limit", joint=np.int64(2), tau=np.float64(23.5))
        got = []
        assert wait_until(lambda: (got.extend(drain(sub)) or True) and len(got) >= 2, 5.0)
    docs = [json.loads(g.payload.to_string()) for g in got]
    assert docs[0]["kind"] == "state" and docs[0]["state"] == "track" and docs[0]["k"] == 39
    assert docs[0]["t_s"] == pytest.approx(0.039)
    assert docs[1] == {
        **docs[1],
        "kind": "safety",
        "reason": "torque_limit",
        "joint": 2,
        "tau": 23.5,
        "seq": 1,
    }
    assert pub.stats()["events_sent"] == 2


# ---------------------------------------------------------------------------- telemetry off
def _cost_us(fn, n: int = 20000) -> np.ndarray:
    ts = np.empty(n)
    pc = time.perf_counter
    for i in range(n):
        t = pc()
        fn(i)
        ts[i] = pc() - t
    return ts * 1e6


def test_no_router_means_telemetry_off_and_a_cheap_no_op(caplog):
    port = free_tcp_port()  # nothing listens there
    rec = make_record(100)
    with caplog.at_level(logging.WARNING, logger="hil.telemetry"):
        pub = open_pub(ZenohOptions.client_of(f"tcp/127.0.0.1:{port}"), "off1")
    assert not pub.enabled
    assert pub.off_reason.startswith(f"no Zenoh router reachable at tcp/127.0.0.1:{port}")
    assert any(r.getMessage().startswith("telemetry off: no Zenoh router") for r in caplog.records)

    def cycle(i: int) -> None:
        pub.publish_cycle(rec, i % 100)
        pub.poll(dict)

    cost = _cost_us(cycle)
    pub.event("state", state="track")
    pub.close()
    assert pub.stats()["batches_sent"] == 0 and pub.failed_puts == 0
    # a no-op: two method calls that return at once
    assert np.median(cost) < 2.0, f"off publisher costs {np.median(cost):.2f} us a cycle"


def test_off_publisher_costs_no_more_than_an_idle_cycle_of_a_live_one(peer_pub):
    pub, _ = peer_pub
    off = open_pub(ZenohOptions.client_of(f"tcp/127.0.0.1:{free_tcp_port()}"), "off2")
    rec = make_record(100)
    off_cost = _cost_us(lambda i: off.publish_cycle(rec, i % 100))
    # the live publisher's calls between batches (19 of 20): rows staged only on the 20th
    on_cost = _cost_us(lambda i: pub.publish_cycle(rec, i % 19) if i % 19 else pub.publish_cycle(rec, 0))
    assert np.median(off_cost) <= np.median(on_cost) * 1.5 + 0.2


def test_port_in_use_means_telemetry_off(peer_pub):
    _pub, port = peer_pub
    other = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "t1")
    assert not other.enabled
    assert "could not open" in other.off_reason and str(port) in other.off_reason
    other.publish_cycle(make_record(30), 25)  # still callable


def test_disabled_and_bad_record():
    pub = open_pub(ZenohOptions(enabled=False), "t5")
    assert not pub.enabled and "disabled" in pub.off_reason
    port = free_tcp_port()
    pub = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), batch_cycles=2), "t6")
    try:
        wrong = np.zeros(10, dtype=[("a", np.float64)])
        pub.publish_cycle(wrong, 0)
        pub.publish_cycle(wrong, 1)  # completes a batch: the copy fails, telemetry goes off
        assert not pub.enabled and "not the published schema" in pub.off_reason
        pub.publish_cycle(wrong, 2)  # and stays callable
    finally:
        pub.close()


# ---------------------------------------------------------------------------- reconnection
def _router(port: int) -> subprocess.Popen:
    code = "import sys; from hil.cli import main; sys.exit(main())"
    p = subprocess.Popen(
        [sys.executable, "-c", code, "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stderr=subprocess.PIPE,
        text=True,
    )
    line = p.stderr.readline()
    assert "listening on" in line, line
    return p


def _stop(p: subprocess.Popen) -> None:
    p.terminate()
    p.wait(timeout=10)


def _flows(pub: TelemetryPublisher, sub, rec: np.ndarray, timeout: float) -> bool:
    """Publish paced batches until the subscriber receives some (or the timeout)."""
    t_end = time.monotonic() + timeout
    k = pub.stats()["last_k"] + 1
    while time.monotonic() < t_end:
        for _ in range(20):
            pub.publish_cycle(rec, k % len(rec))
            k += 1
        if drain(sub):
            return True
        time.sleep(0.02)
    return False


def test_client_resumes_when_the_router_comes_back():
    port = free_tcp_port()
    router = _router(port)
    rec = make_record(2000)
    pub = open_pub(ZenohOptions.client_of(f"tcp/127.0.0.1:{port}"), "rc1")
    sub_s = client_session(port)
    try:
        assert pub.enabled, pub.off_reason
        sub = sub_s.declare_subscriber(pub.keys["telemetry"], zenoh.handlers.RingChannel(1000))
        assert _flows(pub, sub, rec, 5.0)
        _stop(router)
        time.sleep(0.3)
        drain(sub)  # samples in flight when the router went away
        assert not _flows(pub, sub, rec, 0.5)  # nothing gets through, and nothing raises
        router = _router(port)
        assert _flows(pub, sub, rec, 10.0), "telemetry did not resume after the router came back"
        assert pub.failed_puts == 0
    finally:
        pub.close()
        sub_s.close()
        _stop(router)


def test_peer_reaches_a_router_that_starts_later():
    port = free_tcp_port()
    rec = make_record(2000)
    # peer mode with a connect endpoint opens without the router and keeps retrying
    pub = open_pub(ZenohOptions(listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "rc2")
    router = None
    sub_s = None
    try:
        assert pub.enabled, pub.off_reason
        assert not _flows(pub, type("S", (), {"try_recv": staticmethod(lambda: None)}), rec, 0.2)
        router = _router(port)
        sub_s = client_session(port)
        sub = sub_s.declare_subscriber(pub.keys["telemetry"], zenoh.handlers.RingChannel(1000))
        assert _flows(pub, sub, rec, 10.0), "the peer never reached the router"
    finally:
        pub.close()
        if sub_s is not None:
            sub_s.close()
        if router is not None:
            _stop(router)


# ---------------------------------------------------------------------------- the relay process
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is not alive
        return f.read().split(")")[-1].split()[0] != "Z"


def test_relay_owns_zenoh_and_the_control_process_does_not_import_it():
    code = (
        "import sys, json\n"
        "from hil.telemetry.publisher import TelemetryPublisher\n"
        "from hil.telemetry.zenoh_config import ZenohOptions\n"
        f"pub = TelemetryPublisher.open(ZenohOptions(listen=('tcp/127.0.0.1:{free_tcp_port()}',)), 'imp')\n"
        "print(json.dumps([pub.enabled, 'zenoh' in sys.modules, pub.stats()['relay_process']['pid']]))\n"
        "pub.close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    enabled, imported, pid = json.loads(out.stdout.strip().splitlines()[-1])
    assert enabled and not imported and pid > 0
    assert not _alive(pid)  # close() stopped it


def test_relay_killed_mid_run_the_loop_goes_on(caplog):
    port = free_tcp_port()
    pub = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "rk")
    rec = make_record(1000)
    shm_path = pub.ring_path
    assert shm_path is not None and shm_path.exists()
    try:
        relay_pid = pub.stats()["relay_process"]["pid"]
        os.kill(relay_pid, signal.SIGKILL)
        time.sleep(0.2)
        with caplog.at_level(logging.WARNING, logger="hil.telemetry"):
            for k in range(3000):  # 3 liveness checks' worth of cycles
                pub.publish_cycle(rec, k % 1000)
                pub.poll(dict)
        assert not pub.enabled and "relay process exited" in pub.off_reason
        assert any("relay process exited" in r.getMessage() for r in caplog.records)
    finally:
        pub.close()
    assert not shm_path.exists()


def test_relay_ignores_ctrl_c_and_leaves_with_its_parent(tmp_path):
    # a parent that opens a publisher, reports the relay's pid, then gets SIGKILLed
    code = (
        "import sys, time, json\n"
        "from hil.telemetry.publisher import TelemetryPublisher\n"
        "from hil.telemetry.zenoh_config import ZenohOptions\n"
        f"pub = TelemetryPublisher.open(ZenohOptions(listen=('tcp/127.0.0.1:{free_tcp_port()}',)), 'orph')\n"
        "print(json.dumps([pub.stats()['relay_process']['pid'], str(pub.ring_path)]), flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    relay_pid, shm = json.loads(parent.stdout.readline())
    os.kill(relay_pid, signal.SIGINT)  # Ctrl-C goes to the whole process group
    time.sleep(0.3)
    assert _alive(relay_pid), "the relay died of SIGINT before its parent could close it"
    parent.kill()
    parent.wait()
    t_end = time.monotonic() + 5.0
    while _alive(relay_pid) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not _alive(relay_pid), "the relay outlived its parent"
    assert not Path(shm).exists()


def test_status_times_out_when_the_loop_does_not_poll():
    port = free_tcp_port()
    pub = open_pub(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "to")
    try:
        with client_session(port) as s:
            assert wait_until(lambda: linked(pub), 5.0)
            t0 = time.monotonic()
            replies = list(s.get(pub.keys["status"], timeout=5.0))  # nobody calls poll()
            waited = time.monotonic() - t0
        assert len(replies) == 1 and replies[0].err is not None
        assert "did not answer" in replies[0].err.payload.to_string()
        assert 1.5 < waited < 4.0
        assert pub.stats()["relay_process"]["status_timeouts"] == 1
    finally:
        pub.close()

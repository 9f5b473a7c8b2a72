"""The command channel of the shared-memory ring (hil.telemetry.shm, issue 21 section 2): the
relay's side (submit, collect replies) and the control process's side (read, answer) on two
mappings of one file, as the two processes have them. Wrap-around, a full queue (busy),
torn and out-of-order slots; and the publisher's control-process API over a real relay.
"""

from __future__ import annotations

import json
import tracemalloc

import pytest

from hil.data.record import cycle_dtype
from hil.ports import free_tcp_port
from hil.telemetry.control import ControlOptions
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.shm import C_CMD_R, C_CMD_W, CMD_SLOTS, CMD_TEXT_BYTES, SHM_VERSION, Ring
from hil.telemetry.zenoh_config import ZenohOptions

ITEMSIZE = cycle_dtype(0).itemsize


@pytest.fixture
def rings():
    """(the control process's ring, the relay's view of the same file)."""
    ctl = Ring.create_temp("cmdtest", ITEMSIZE, 80)
    relay = Ring.attach(ctl.path, ITEMSIZE, 80)
    try:
        yield ctl, relay
    finally:
        relay.close()
        ctl.unlink()
        ctl.close()


def cmd(i: int) -> bytes:
    return json.dumps({"op": "gains", "set": {"alpha1": float(i)}, "id": f"c{i}"}).encode()


def test_the_version_says_the_layout_has_a_command_channel(rings):
    ctl, relay = rings
    assert SHM_VERSION == 2 and int(relay.ctrl[1]) == 2
    assert ctl.mm.size() == ctl.off_cmd_reply + CMD_SLOTS * 4096


def test_commands_go_through_in_order_over_several_wrap_arounds(rings):
    ctl, relay = rings
    n = CMD_SLOTS * 3 + 5
    for i in range(n):
        seq = relay.submit_command(cmd(i))
        assert seq == i
        assert relay.command_reply(seq) is None  # not answered yet
        assert ctl.read_command(seq) == cmd(i)
        ctl.write_command_reply(seq, b'{"ok":true,"n":%d}' % i)
        assert relay.command_reply(seq) == b'{"ok":true,"n":%d}' % i
    assert int(ctl.ctrl[C_CMD_W]) == int(ctl.ctrl[C_CMD_R]) == n


def test_a_full_queue_is_busy_until_the_control_process_answers(rings):
    ctl, relay = rings
    seqs = [relay.submit_command(cmd(i)) for i in range(CMD_SLOTS)]
    assert seqs == list(range(CMD_SLOTS))
    assert relay.submit_command(cmd(99)) is None  # busy: CMD_SLOTS wait unanswered
    # the oldest request is intact: the refused one did not overwrite its slot
    assert ctl.read_command(0) == cmd(0)
    ctl.write_command_reply(0, b'{"ok":true}')
    assert relay.submit_command(cmd(64)) == CMD_SLOTS  # room for one more
    assert relay.submit_command(cmd(65)) is None
    assert ctl.read_command(CMD_SLOTS) == cmd(64)
    assert relay.command_reply(0) == b'{"ok":true}'


def test_a_torn_request_or_reply_is_not_read(rings):
    ctl, relay = rings
    seq = relay.submit_command(cmd(1))
    slot = seq % CMD_SLOTS
    relay.cmd_hdr[slot][0] = -1  # the relay caught while rewriting the slot
    assert ctl.read_command(seq) is None
    relay.cmd_hdr[slot][0] = seq + CMD_SLOTS  # another command's slot by now
    assert ctl.read_command(seq) is None
    relay.cmd_hdr[slot][0] = seq
    relay.cmd_hdr[slot][1] = CMD_TEXT_BYTES + 1  # a length no writer can have written
    assert ctl.read_command(seq) is None
    relay.cmd_hdr[slot][1] = len(cmd(1))
    assert ctl.read_command(seq) == cmd(1)
    ctl.write_command_reply(seq, b'{"ok":true}')
    ctl.cmd_reply_hdr[slot][0] = -1  # a reply being rewritten: reported lost, never half-read
    assert relay.command_reply(seq) == b""


def test_a_reply_answered_out_of_order_is_reported_lost_not_mistaken(rings):
    ctl, relay = rings
    a, b = relay.submit_command(cmd(1)), relay.submit_command(cmd(2))
    ctl.write_command_reply(b, b'{"ok":true,"for":"b"}')  # C_CMD_R jumps past a
    assert relay.command_reply(a) == b""  # answered past it, its slot holds nothing for it
    assert relay.command_reply(b) == b'{"ok":true,"for":"b"}'


def test_texts_longer_than_a_slot_are_refused(rings):
    ctl, relay = rings
    with pytest.raises(ValueError, match="at most 4080"):
        relay.submit_command(b"x" * (CMD_TEXT_BYTES + 1))
    seq = relay.submit_command(b"x" * CMD_TEXT_BYTES)  # exactly a slot
    assert ctl.read_command(seq) == b"x" * CMD_TEXT_BYTES
    with pytest.raises(ValueError, match="at most 4080"):
        ctl.write_command_reply(seq, b"y" * (CMD_TEXT_BYTES + 1))


# ----------------------------------------------------------------------------- the publisher's API
@pytest.fixture
def control_pub():
    port = free_tcp_port()
    pub = TelemetryPublisher.open(
        ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "cmdpub", control=ControlOptions(enabled=True)
    )
    try:
        assert pub.enabled and pub.control_enabled, pub.off_reason
        yield pub
    finally:
        pub.close()


def test_take_and_answer_over_the_ring_the_relay_created(control_pub):
    pub = control_pub
    relay_view = Ring.attach(pub.ring_path, pub.dtype.itemsize, pub._max_rows)
    try:
        assert pub.take_command() is None
        seqs = [relay_view.submit_command(cmd(i)) for i in range(3)]
        taken = [pub.take_command() for _ in range(3)]
        assert [t[0] for t in taken] == seqs and [t[1] for t in taken] == [cmd(i) for i in range(3)]
        assert pub.take_command() is None
        with pytest.raises(ValueError, match="was not taken"):
            pub.answer_command(seqs[-1] + 1, b"{}")
        with pytest.raises(TypeError, match="must be bytes"):
            pub.answer_command(seqs[0], "{}")  # type: ignore[arg-type]
        pub.answer_command(seqs[0], b'{"ok":true}')
        with pytest.raises(ValueError, match="answered already"):
            pub.answer_command(seqs[0], b'{"ok":true}')
        pub.answer_command(seqs[1], b"z" * (CMD_TEXT_BYTES + 10))  # too long: replaced by a refusal
        assert json.loads(relay_view.command_reply(seqs[1]))["error"] == "reply of 4090 bytes: at most 4080"
        assert relay_view.command_reply(seqs[0]) == b'{"ok":true}'
        assert pub.stats()["commands_taken"] == 3 and pub.stats()["commands_answered"] == 2
    finally:
        relay_view.close()


def test_taking_no_command_allocates_nothing_that_stays(control_pub):
    """The loop calls take_command() every cycle: when nothing waits it must leave no garbage
    behind (what it allocates, a numpy scalar in the comparison, is freed at once)."""
    pub = control_pub
    for _ in range(100):
        pub.take_command()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for _ in range(10_000):
            pub.take_command()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(
        s.size_diff for s in after.compare_to(before, "filename") if "publisher.py" in str(s.traceback)
    )
    assert grown <= 0, grown


def test_without_the_control_plane_take_command_is_none():
    port = free_tcp_port()
    for options, control in (
        (ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), None),  # control off (the default)
        (ZenohOptions(enabled=False), ControlOptions(enabled=True)),  # telemetry off
    ):
        pub = TelemetryPublisher.open(options, "cmdoff", control=control)
        try:
            assert not pub.control_enabled
            assert pub.take_command() is None
            pub.answer_command(0, b"{}")  # nothing to answer: no effect, no error
        finally:
            pub.close()

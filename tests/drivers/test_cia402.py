"""The CiA 402 tables against the statusword/controlword codings of the standard."""

import pytest

from drivers import cia402
from drivers.cia402 import Command, State


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, State.NOT_READY_TO_SWITCH_ON),
        (0x0250, State.SWITCH_ON_DISABLED),  # remote + voltage enabled bits set
        (0x0231, State.READY_TO_SWITCH_ON),
        (0x0233, State.SWITCHED_ON),
        (0x1637, State.OPERATION_ENABLED),  # target reached, follows target
        (0x0217, State.QUICK_STOP_ACTIVE),
        (0x021F, State.FAULT_REACTION_ACTIVE),
        (0x0218, State.FAULT),
        (0x0208, State.FAULT),
    ],
)
def test_decode_statusword(statusword, state):
    assert cia402.decode_state(statusword) is state


def test_state_of_every_reported_statusword_round_trips():
    for state, word in cia402.STATUSWORD_OF_STATE.items():
        assert cia402.decode_state(word | cia402.SW_REMOTE | cia402.SW_VOLTAGE_ENABLED) is state


@pytest.mark.parametrize(
    ("controlword", "command"),
    [
        (0x0006, Command.SHUTDOWN),
        (0x0007, Command.SWITCH_ON),
        (0x000F, Command.ENABLE_OPERATION),
        (0x0000, Command.DISABLE_VOLTAGE),
        (0x000D, Command.DISABLE_VOLTAGE),  # bit 1 clear wins
        (0x0002, Command.QUICK_STOP),
        (0x000B, Command.QUICK_STOP),
    ],
)
def test_decode_controlword(controlword, command):
    assert cia402.decode_command(controlword) is command


def test_fault_reset_is_an_edge():
    assert cia402.is_fault_reset_edge(0x0000, 0x0080)
    assert not cia402.is_fault_reset_edge(0x0080, 0x0080)


def test_walk_to_operation_enabled_one_transition_at_a_time():
    state, words = State.FAULT, []
    while True:
        step = cia402.next_controlword(state, State.OPERATION_ENABLED)
        if step is None:
            break
        word, state = step
        words.append(word)
    assert state is State.OPERATION_ENABLED
    assert words == [0x0080, 0x0006, 0x0007, 0x000F]


def test_drive_reactions_follow_the_master_walk():
    """Each controlword the master sends moves the drive's table to the state it expected."""
    for (frm, to), (command, _num) in cia402.TRANSITIONS.items():
        if command is Command.FAULT_RESET:
            continue
        word = cia402.controlword_for(command)
        assert cia402.DRIVE_REACTIONS[(frm, cia402.decode_command(word))] is to, (frm, to)


def test_no_step_when_drive_moves_by_itself():
    assert cia402.next_controlword(State.NOT_READY_TO_SWITCH_ON, State.OPERATION_ENABLED) is None
    assert cia402.next_controlword(State.FAULT_REACTION_ACTIVE, State.OPERATION_ENABLED) is None
    assert cia402.next_controlword(State.OPERATION_ENABLED, State.OPERATION_ENABLED) is None

"""CiA 402 drive state machine as data (CiA 402-2 / IEC 61800-7-201, figure "state machine").

Three tables, read by both the master (which walks a drive to a target state) and the
emulated drive (which reacts to controlwords):
- `STATUSWORD_PATTERNS`: state -> (mask, value) of the statusword;
- `COMMANDS`: command -> (mask, value) of the controlword, and the word a master sends;
- `TRANSITIONS`: (from, to) -> command, with the transition number of the standard.
Plus `NEXT_STEP`: target -> {state: the next state on the way}, so that a master takes one
transition per cycle and never blocks.
"""

from __future__ import annotations

import enum
from typing import Final


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "Not ready to switch on"
    SWITCH_ON_DISABLED = "Switch on disabled"
    READY_TO_SWITCH_ON = "Ready to switch on"
    SWITCHED_ON = "Switched on"
    OPERATION_ENABLED = "Operation enabled"
    QUICK_STOP_ACTIVE = "Quick stop active"
    FAULT_REACTION_ACTIVE = "Fault reaction active"
    FAULT = "Fault"
    UNKNOWN = "Unknown"  # a statusword that matches no pattern


S = State

# Statusword bits 0-3, 5, 6 (CiA 402 table "state coding").
STATUSWORD_PATTERNS: Final[dict[State, tuple[int, int]]] = {
    S.NOT_READY_TO_SWITCH_ON: (0x004F, 0x0000),
    S.SWITCH_ON_DISABLED: (0x004F, 0x0040),
    S.READY_TO_SWITCH_ON: (0x006F, 0x0021),
    S.SWITCHED_ON: (0x006F, 0x0023),
    S.OPERATION_ENABLED: (0x006F, 0x0027),
    S.QUICK_STOP_ACTIVE: (0x006F, 0x0007),
    S.FAULT_REACTION_ACTIVE: (0x004F, 0x000F),
    S.FAULT: (0x004F, 0x0008),
}

# Other statusword bits a drive sets in every state.
SW_VOLTAGE_ENABLED: Final = 1 << 4
SW_WARNING: Final = 1 << 7
SW_REMOTE: Final = 1 << 9
SW_TARGET_REACHED: Final = 1 << 10
SW_INTERNAL_LIMIT_ACTIVE: Final = 1 << 11
# Bit 12 in cyclic synchronous modes: "target value ignored" when 0, "drive follows" when 1.
SW_DRIVE_FOLLOWS_TARGET: Final = 1 << 12

# Value a drive reports in a state (quick stop bit 5 set where the pattern leaves it free).
STATUSWORD_OF_STATE: Final[dict[State, int]] = {
    S.NOT_READY_TO_SWITCH_ON: 0x0000,
    S.SWITCH_ON_DISABLED: 0x0040,
    S.READY_TO_SWITCH_ON: 0x0021,
    S.SWITCHED_ON: 0x0023,
    S.OPERATION_ENABLED: 0x0027,
    S.QUICK_STOP_ACTIVE: 0x0007,
    S.FAULT_REACTION_ACTIVE: 0x000F,
    S.FAULT: 0x0008,
}


class Command(enum.Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    DISABLE_OPERATION = "disable operation"
    ENABLE_OPERATION = "enable operation"
    FAULT_RESET = "fault reset"


C = Command

# Controlword bits 0-3 and 7 (CiA 402 table "command coding"): (mask, value), and the word a
# master sends. Decoding order matters: fault reset is an edge of bit 7 and is handled by the
# drive before this table; disable voltage (bit 1 = 0) wins over everything else, then quick
# stop (bit 2 = 0).
COMMANDS: Final[dict[Command, tuple[int, int, int]]] = {
    # command: (mask, value, word to send)
    C.DISABLE_VOLTAGE: (0x0082, 0x0000, 0x0000),
    C.QUICK_STOP: (0x0086, 0x0002, 0x0002),
    C.SHUTDOWN: (0x0087, 0x0006, 0x0006),
    C.SWITCH_ON: (0x008F, 0x0007, 0x0007),
    C.DISABLE_OPERATION: (0x008F, 0x0007, 0x0007),  # same coding as switch on
    C.ENABLE_OPERATION: (0x008F, 0x000F, 0x000F),
    C.FAULT_RESET: (0x0080, 0x0080, 0x0080),
}
CONTROLWORD_DECODE_ORDER: Final = (
    C.DISABLE_VOLTAGE,
    C.QUICK_STOP,
    C.SHUTDOWN,
    C.SWITCH_ON,  # == disable operation in Operation enabled
    C.ENABLE_OPERATION,
)
CW_FAULT_RESET_BIT: Final = 1 << 7
CW_HALT_BIT: Final = 1 << 8

# (from, to) -> (command, transition number of the standard)
TRANSITIONS: Final[dict[tuple[State, State], tuple[Command, int]]] = {
    (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON): (C.SHUTDOWN, 2),
    (S.READY_TO_SWITCH_ON, S.SWITCHED_ON): (C.SWITCH_ON, 3),
    (S.SWITCHED_ON, S.OPERATION_ENABLED): (C.ENABLE_OPERATION, 4),
    (S.OPERATION_ENABLED, S.SWITCHED_ON): (C.DISABLE_OPERATION, 5),
    (S.SWITCHED_ON, S.READY_TO_SWITCH_ON): (C.SHUTDOWN, 6),
    (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED): (C.DISABLE_VOLTAGE, 7),
    (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON): (C.SHUTDOWN, 8),
    (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED): (C.DISABLE_VOLTAGE, 9),
    (S.SWITCHED_ON, S.SWITCH_ON_DISABLED): (C.DISABLE_VOLTAGE, 10),
    (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE): (C.QUICK_STOP, 11),
    (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED): (C.DISABLE_VOLTAGE, 12),
    (S.FAULT, S.SWITCH_ON_DISABLED): (C.FAULT_RESET, 15),
    (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED): (C.ENABLE_OPERATION, 16),
}
# Transitions the drive takes by itself: 0 (power on), 1 (self-test done), 13 (fault
# detected: any state -> Fault reaction active), 14 (fault reaction done -> Fault).
AUTOMATIC_TRANSITIONS: Final = {
    S.NOT_READY_TO_SWITCH_ON: (S.SWITCH_ON_DISABLED, 1),
    S.FAULT_REACTION_ACTIVE: (S.FAULT, 14),
}

# The way to Operation enabled and back down, one transition at a time.
NEXT_STEP: Final[dict[State, dict[State, State]]] = {
    S.OPERATION_ENABLED: {
        S.SWITCH_ON_DISABLED: S.READY_TO_SWITCH_ON,
        S.READY_TO_SWITCH_ON: S.SWITCHED_ON,
        S.SWITCHED_ON: S.OPERATION_ENABLED,
        S.QUICK_STOP_ACTIVE: S.OPERATION_ENABLED,
        S.FAULT: S.SWITCH_ON_DISABLED,
    },
    S.SWITCH_ON_DISABLED: {
        S.READY_TO_SWITCH_ON: S.SWITCH_ON_DISABLED,
        S.SWITCHED_ON: S.SWITCH_ON_DISABLED,
        S.OPERATION_ENABLED: S.SWITCH_ON_DISABLED,
        S.QUICK_STOP_ACTIVE: S.SWITCH_ON_DISABLED,
        S.FAULT: S.SWITCH_ON_DISABLED,
    },
    S.SWITCHED_ON: {
        S.SWITCH_ON_DISABLED: S.READY_TO_SWITCH_ON,
        S.READY_TO_SWITCH_ON: S.SWITCHED_ON,
        S.OPERATION_ENABLED: S.SWITCHED_ON,
        S.QUICK_STOP_ACTIVE: S.SWITCH_ON_DISABLED,
        S.FAULT: S.SWITCH_ON_DISABLED,
    },
}


def decode_state(statusword: int) -> State:
    """The state a statusword reports (`State.UNKNOWN` if none matches)."""
    for state, (mask, value) in STATUSWORD_PATTERNS.items():
        if statusword & mask == value:
            return state
    return S.UNKNOWN


def decode_command(controlword: int) -> Command | None:
    """The level-coded command of a controlword (fault reset is an edge: see `is_fault_reset_edge`)."""
    for command in CONTROLWORD_DECODE_ORDER:
        mask, value, _ = COMMANDS[command]
        if controlword & mask == value:
            return command
    return None


def is_fault_reset_edge(previous_controlword: int, controlword: int) -> bool:
    return bool(controlword & CW_FAULT_RESET_BIT) and not previous_controlword & CW_FAULT_RESET_BIT


def controlword_for(command: Command) -> int:
    return COMMANDS[command][2]


def next_controlword(current: State, target: State) -> tuple[int, State] | None:
    """The controlword that takes a drive one transition from `current` toward `target`, and
    the state it leads to; None when already there or when the drive moves by itself
    (Not ready to switch on, Fault reaction active) or the state is unknown."""
    if current == target:
        return None
    nxt = NEXT_STEP.get(target, {}).get(current)
    if nxt is None:
        return None
    command, _ = TRANSITIONS[(current, nxt)]
    return controlword_for(command), nxt


# Drive side: (state, command) -> next state. Commands not listed leave the state unchanged.
DRIVE_REACTIONS: Final[dict[tuple[State, Command], State]] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): S.SWITCHED_ON,  # 3 (then 4 next cycle)
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.OPERATION_ENABLED, C.SWITCH_ON): S.SWITCHED_ON,  # 5 (disable operation)
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 16
}

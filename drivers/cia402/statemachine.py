"""The CiA 402 power state machine: statusword decoding (master side) and controlword
transitions (device side), so that both ends share one reading of the profile."""

from __future__ import annotations

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

# state -> (mask, value) of the statusword, CiA 402 table 30
STATUS_PATTERNS = {
    NOT_READY: (0x4F, 0x00),
    SWITCH_ON_DISABLED: (0x4F, 0x40),
    READY: (0x6F, 0x21),
    SWITCHED_ON: (0x6F, 0x23),
    OPERATION_ENABLED: (0x6F, 0x27),
    QUICK_STOP_ACTIVE: (0x6F, 0x07),
    FAULT_REACTION: (0x4F, 0x0F),
    FAULT: (0x4F, 0x08),
}
FOLLOWING_ERROR_BIT = 1 << 13  # statusword bit 13 in cyclic synchronous position mode
VOLTAGE_ENABLED_BIT = 1 << 4
WARNING_BIT = 1 << 7
REMOTE_BIT = 1 << 9

# controlword commands
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_FAULT_RESET = 0x80


def state_of(statusword: int) -> str:
    """The power state a statusword shows."""
    for state, (mask, value) in STATUS_PATTERNS.items():
        if statusword & mask == value:
            return state
    return NOT_READY


def statusword_of(state: str, following_error: bool = False) -> int:
    """A statusword showing `state` (voltage enabled and remote set as a drive would)."""
    word = STATUS_PATTERNS[state][1] | REMOTE_BIT
    if state in (READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE):
        word |= VOLTAGE_ENABLED_BIT
    if following_error:
        word |= FOLLOWING_ERROR_BIT
    return word


def next_state(state: str, controlword: int, previous_controlword: int) -> str:
    """The device's state after receiving `controlword` (CiA 402 transitions 2-16)."""
    if state in (FAULT, FAULT_REACTION):
        # Only a rising edge of the fault-reset bit leaves FAULT (transition 15).
        if state == FAULT and controlword & CW_FAULT_RESET and not previous_controlword & CW_FAULT_RESET:
            return SWITCH_ON_DISABLED
        return state
    if controlword & 0x02 == 0:  # disable voltage (transitions 7, 9, 10, 12)
        return SWITCH_ON_DISABLED
    if controlword & 0x04 == 0:  # quick stop (transition 11; elsewhere like disable voltage)
        return QUICK_STOP_ACTIVE if state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE) else SWITCH_ON_DISABLED
    low = controlword & 0x0F
    if low == CW_SHUTDOWN:  # transitions 2, 6, 8
        return READY if state in (SWITCH_ON_DISABLED, READY, SWITCHED_ON, OPERATION_ENABLED) else state
    if low == CW_SWITCH_ON:  # transitions 3, 5
        return {READY: SWITCHED_ON, SWITCHED_ON: SWITCHED_ON, OPERATION_ENABLED: SWITCHED_ON}.get(state, state)
    if low == CW_ENABLE_OPERATION:  # transitions 4, 16 (and 3+4 from READY)
        if state in (READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE):
            return OPERATION_ENABLED
    return state

"""The CiA 402 (DS402) drive state machine, written once for every transport (CANopen, EtherCAT).

Pure functions over the statusword and the controlword: which state a statusword reports, and
which controlword moves the drive one step towards the state wanted (the transitions of the
profile: 2 shutdown, 3 switch on, 4 enable operation, 5 disable operation, 9/12 disable voltage,
11 quick stop, 15 fault reset on a rising edge of bit 7). The drive does the transition; the
caller writes the word each cycle and reads the state back, so nothing here waits.
"""

from __future__ import annotations

from enum import StrEnum


class State(StrEnum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value) → state, as the profile (and canopen's State402.SW_MASK) defines them
_STATES = [
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
]

# controlwords
SHUTDOWN = 0x0006
SWITCH_ON = 0x0007
ENABLE_OPERATION = 0x000F
DISABLE_VOLTAGE = 0x0000
QUICK_STOP = 0x0002
DISABLE_OPERATION = 0x0007
FAULT_RESET = 0x0080

STATUSWORD = {  # the statusword a drive reports in each state (bits 0–6; 4 voltage enabled where it is)
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0031,
    State.SWITCHED_ON: 0x0033,
    State.OPERATION_ENABLED: 0x0037,
    State.QUICK_STOP_ACTIVE: 0x0017,
    State.FAULT_REACTION_ACTIVE: 0x001F,
    State.FAULT: 0x0008,
}

# modes of operation (0x6060 / 0x6061)
PROFILE_TORQUE = 4
CYCLIC_SYNCHRONOUS_TORQUE = 10


def state_of(statusword: int) -> State:
    for mask, value, state in _STATES:
        if statusword & mask == value:
            return state
    raise ValueError(f"statusword 0x{statusword:04X} is no CiA 402 state")


def controlword_towards(current: State, wanted: State, previous_controlword: int = 0) -> int:
    """The controlword for the next step from ``current`` towards ``wanted`` (``OPERATION_ENABLED``
    or ``SWITCH_ON_DISABLED``). In fault it alternates 0 and the fault-reset bit, because the reset
    acts on the rising edge."""
    if current in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        if current == State.FAULT_REACTION_ACTIVE:
            return DISABLE_VOLTAGE
        return DISABLE_VOLTAGE if previous_controlword & FAULT_RESET else FAULT_RESET
    if wanted == State.SWITCH_ON_DISABLED:
        return DISABLE_VOLTAGE
    if wanted != State.OPERATION_ENABLED:
        raise ValueError(f"can only drive towards operation enabled or switch on disabled, not {wanted}")
    return {
        State.NOT_READY_TO_SWITCH_ON: DISABLE_VOLTAGE,  # the drive leaves it by itself
        State.SWITCH_ON_DISABLED: SHUTDOWN,
        State.READY_TO_SWITCH_ON: SWITCH_ON,
        State.SWITCHED_ON: ENABLE_OPERATION,
        State.OPERATION_ENABLED: ENABLE_OPERATION,
        State.QUICK_STOP_ACTIVE: DISABLE_VOLTAGE,  # back through switch on disabled (whatever 0x605A says)
    }[current]


def drive_transition(state: State, controlword: int, previous_controlword: int) -> State:
    """What a drive does with a controlword (the simulator's side of the same table)."""
    cw = controlword & 0x008F
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        rising = controlword & FAULT_RESET and not previous_controlword & FAULT_RESET
        return State.SWITCH_ON_DISABLED if state == State.FAULT and rising else state
    if cw & 0x0002 == 0:  # disable voltage (bit 1 clear): transitions 7, 9, 10, 12
        return State.SWITCH_ON_DISABLED
    if cw & 0x0004 == 0:  # quick stop (bit 2 clear, active low): 11 from operation enabled, else 7/10
        return State.QUICK_STOP_ACTIVE if state == State.OPERATION_ENABLED else State.SWITCH_ON_DISABLED
    if state == State.QUICK_STOP_ACTIVE:
        return state  # leaves only by disable voltage here (0x605A = 2: no way back to enabled)
    low = cw & 0x000F
    if low == SHUTDOWN:  # 2, 6, 8
        return State.READY_TO_SWITCH_ON if state != State.NOT_READY_TO_SWITCH_ON else state
    if low == SWITCH_ON:  # 3, 5
        return State.SWITCHED_ON if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                              State.OPERATION_ENABLED) else state
    if low == ENABLE_OPERATION:  # 4
        return State.OPERATION_ENABLED if state in (State.SWITCHED_ON, State.OPERATION_ENABLED) else state
    return state

"""The part of the EPOS object dictionary we use, CiA 402 bits, and the EPOS error codes.

Sources: CiA 402 (drive profile) as implemented by the EPOS firmware, and the EPOS
communication guide's table of communication error codes. Units are the drive's own:
positions in quadcounts (qc) of the motor encoder, velocities in motor rpm, accelerations
in motor rpm/s.
"""

from __future__ import annotations

from drivers.servo import ServoState

# -- objects: (index, subindex) ---------------------------------------------------------
DEVICE_TYPE = (0x1000, 0)
ERROR_REGISTER = (0x1001, 0)
ERROR_CODE = (0x603F, 0)  # the drive's current fault (e.g. 0x8611 following error)
CONTROLWORD = (0x6040, 0)
STATUSWORD = (0x6041, 0)
QUICK_STOP_OPTION = (0x605A, 0)
MODES_OF_OPERATION = (0x6060, 0)
MODES_OF_OPERATION_DISPLAY = (0x6061, 0)
POSITION_DEMAND = (0x6062, 0)
POSITION_ACTUAL = (0x6064, 0)
TARGET_POSITION = (0x607A, 0)
HOME_OFFSET = (0x607C, 0)
MIN_POSITION_LIMIT = (0x607D, 1)
MAX_POSITION_LIMIT = (0x607D, 2)
MAX_PROFILE_VELOCITY = (0x607F, 0)
PROFILE_VELOCITY = (0x6081, 0)
PROFILE_ACCELERATION = (0x6083, 0)
PROFILE_DECELERATION = (0x6084, 0)
QUICK_STOP_DECELERATION = (0x6085, 0)
HOMING_METHOD = (0x6098, 0)
HOMING_SPEED_SWITCH_SEARCH = (0x6099, 1)
HOMING_SPEED_ZERO_SEARCH = (0x6099, 2)
HOMING_ACCELERATION = (0x609A, 0)

# -- modes of operation (0x6060) ----------------------------------------------------------
MODE_PROFILE_POSITION = 1
MODE_HOMING = 6

# -- homing methods (0x6098) against the home switch, without index pulse ---------------
HOMING_HOME_SWITCH_POSITIVE = 23  # approach the sensor moving in the positive direction
HOMING_HOME_SWITCH_NEGATIVE = 27  # approach it moving negative
HOMING_METHODS = {HOMING_HOME_SWITCH_POSITIVE: +1, HOMING_HOME_SWITCH_NEGATIVE: -1}

# -- controlword (0x6040) -----------------------------------------------------------------
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2  # active LOW: 0 requests a quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_NEW_SETPOINT = 1 << 4  # profile position: rising edge starts a move; homing: start homing
CW_CHANGE_IMMEDIATELY = 1 << 5
CW_RELATIVE = 1 << 6
CW_FAULT_RESET = 1 << 7  # rising edge
CW_HALT = 1 << 8

CMD_DISABLE_VOLTAGE = 0x0000
CMD_QUICK_STOP = 0x0002
CMD_SHUTDOWN = 0x0006
CMD_SWITCH_ON = 0x0007  # also "disable operation" from OPERATION_ENABLED
CMD_ENABLE_OPERATION = 0x000F
CMD_START_MOVE = 0x003F  # enable operation + new set-point + change immediately, absolute
CMD_START_HOMING = 0x001F  # enable operation + start homing
CMD_FAULT_RESET = 0x0080

# -- statusword (0x6041) ------------------------------------------------------------------
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # active LOW: 0 while a quick stop is active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_SETPOINT_ACK = 1 << 12  # profile position mode
SW_HOMING_ATTAINED = 1 << 12  # homing mode
SW_FOLLOWING_ERROR = 1 << 13  # profile position mode
SW_HOMING_ERROR = 1 << 13  # homing mode
SW_HOMED = 1 << 15  # EPOS: position referenced to home position

# The CiA 402 state is read from these bits; (mask, value) pairs from the drive profile.
_STATE_PATTERNS: tuple[tuple[int, int, ServoState], ...] = (
    (0x4F, 0x00, ServoState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, ServoState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, ServoState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, ServoState.SWITCHED_ON),
    (0x6F, 0x27, ServoState.OPERATION_ENABLED),
    (0x6F, 0x07, ServoState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, ServoState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, ServoState.FAULT),
)

# The low statusword bits that each state reports (the twin writes these).
STATE_BITS: dict[ServoState, int] = {
    ServoState.NOT_READY_TO_SWITCH_ON: 0x00,
    ServoState.SWITCH_ON_DISABLED: 0x40,
    ServoState.READY_TO_SWITCH_ON: 0x21,
    ServoState.SWITCHED_ON: 0x23,
    ServoState.OPERATION_ENABLED: 0x27,
    ServoState.QUICK_STOP_ACTIVE: 0x07,
    ServoState.FAULT_REACTION_ACTIVE: 0x0F,
    ServoState.FAULT: 0x08,
}


def state_from_statusword(statusword: int) -> ServoState:
    for mask, value, state in _STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return ServoState.UNKNOWN


# -- communication error codes (the dword at the start of every answer) ------------------
ERR_NONE = 0x00000000
ERR_TOGGLE = 0x05030000
ERR_SDO_TIMEOUT = 0x05040000
ERR_COMMAND_UNKNOWN = 0x05040001
ERR_OUT_OF_MEMORY = 0x05040005
ERR_UNSUPPORTED_ACCESS = 0x06010000
ERR_WRITE_ONLY = 0x06010001
ERR_READ_ONLY = 0x06010002
ERR_OBJECT_DOES_NOT_EXIST = 0x06020000
ERR_PARAMETER_INCOMPATIBLE = 0x06040043
ERR_INTERNAL_INCOMPATIBLE = 0x06040047
ERR_HARDWARE = 0x06060000
ERR_LENGTH = 0x06070010
ERR_SUBINDEX_DOES_NOT_EXIST = 0x06090011
ERR_VALUE_RANGE = 0x06090030
ERR_VALUE_TOO_HIGH = 0x06090031
ERR_VALUE_TOO_LOW = 0x06090032
ERR_GENERAL = 0x08000000
ERR_DEVICE_STATE = 0x08000022
ERR_WRONG_NMT_STATE = 0x0F00FFC0
ERR_ILLEGAL_COMMAND = 0x0F00FFBF
ERR_NODE_ID = 0x0F00FFB9

ERROR_MESSAGES: dict[int, str] = {
    ERR_NONE: "no error",
    ERR_TOGGLE: "toggle bit not alternated",
    ERR_SDO_TIMEOUT: "SDO protocol timed out",
    ERR_COMMAND_UNKNOWN: "client/server command specifier not valid or unknown",
    ERR_OUT_OF_MEMORY: "out of memory",
    ERR_UNSUPPORTED_ACCESS: "unsupported access to an object",
    ERR_WRITE_ONLY: "attempt to read a write-only object",
    ERR_READ_ONLY: "attempt to write a read-only object",
    ERR_OBJECT_DOES_NOT_EXIST: "object does not exist in the object dictionary",
    ERR_PARAMETER_INCOMPATIBLE: "general parameter incompatibility",
    ERR_INTERNAL_INCOMPATIBLE: "general internal incompatibility in the device",
    ERR_HARDWARE: "access failed due to a hardware error",
    ERR_LENGTH: "data type does not match, length of service parameter does not match",
    ERR_SUBINDEX_DOES_NOT_EXIST: "subindex does not exist",
    ERR_VALUE_RANGE: "value range of parameter exceeded",
    ERR_VALUE_TOO_HIGH: "value of parameter written too high",
    ERR_VALUE_TOO_LOW: "value of parameter written too low",
    ERR_GENERAL: "general error",
    ERR_DEVICE_STATE: "data cannot be transferred or stored because of the present device state",
    ERR_WRONG_NMT_STATE: "wrong NMT state",
    ERR_ILLEGAL_COMMAND: "illegal command",
    ERR_NODE_ID: "wrong node id",
}


def error_message(code: int) -> str:
    return ERROR_MESSAGES.get(code, "unknown error code")


# -- drive fault codes (0x603F) -----------------------------------------------------------
FAULT_NONE = 0x0000
FAULT_GENERIC = 0x1000
FAULT_OVER_CURRENT = 0x2310
FAULT_OVER_VOLTAGE = 0x3210
FAULT_UNDER_VOLTAGE = 0x3220
FAULT_OVER_TEMPERATURE = 0x4210
FAULT_ENCODER = 0x7320
FAULT_FOLLOWING_ERROR = 0x8611
FAULT_NEGATIVE_LIMIT = 0xFF06   # the EPOS's digital input configured as the negative limit switch went active
FAULT_POSITIVE_LIMIT = 0xFF07   # ...the positive one

FAULT_MESSAGES: dict[int, str] = {
    FAULT_NONE: "no fault",
    FAULT_GENERIC: "generic error",
    FAULT_OVER_CURRENT: "over-current: check the motor wiring and that the arm is not blocked",
    FAULT_OVER_VOLTAGE: "over-voltage: check the supply",
    FAULT_UNDER_VOLTAGE: "under-voltage: check the 24 V supply",
    FAULT_OVER_TEMPERATURE: "over-temperature: let the drive cool, check the duty cycle",
    FAULT_ENCODER: "position sensor (encoder) error: check the encoder cable",
    FAULT_FOLLOWING_ERROR: "following error: the arm could not follow the profile — check for an obstruction "
    "or lower the profile velocity/acceleration",
    FAULT_NEGATIVE_LIMIT: "negative limit switch: the arm ran onto its limit switch — check the arm's path and "
    "the switch wiring, move it off the switch after the fault reset, then home it",
    FAULT_POSITIVE_LIMIT: "positive limit switch: the arm ran onto its limit switch — check the arm's path and "
    "the switch wiring, move it off the switch after the fault reset, then home it",
}


def fault_message(code: int) -> str:
    return FAULT_MESSAGES.get(code, "unknown drive fault")

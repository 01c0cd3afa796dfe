"""PX4's side of the MAVLink contract: custom flight modes and the offboard setpoint the stack uses.

Both ends use it: the autopilot model of ``skydodge sitl --fc px4`` (:mod:`skydodge.simbridge.autopilot`) and
the companion flying it (:mod:`skydodge.companion.offboard`), as they would a real PX4.

- **Custom modes** (PX4's ``px4_custom_mode.h``): HEARTBEAT's and SET_MODE's ``custom_mode`` carries
  the main mode in bits 16-23 and the sub mode in bits 24-31 (the low 16 bits are reserved);
  ``MAV_CMD_DO_SET_MODE`` takes them as param2 and param3, with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``
  in param1.
- **The CTBR setpoint**: ``SET_ATTITUDE_TARGET`` with ``type_mask`` = attitude ignored (bit 7) and
  body rates (FRD, rad/s) + collective thrust (0..1) used.
"""

from __future__ import annotations

# PX4_CUSTOM_MAIN_MODE and PX4_CUSTOM_SUB_MODE_AUTO.
MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
MAIN_AUTO, MAIN_OFFBOARD = 4, 6
SUB_LOITER, SUB_LAND = 3, 6
HOLD = (MAIN_AUTO, SUB_LOITER)  # AUTO.LOITER
LAND = (MAIN_AUTO, SUB_LAND)  # AUTO.LAND
OFFBOARD = (MAIN_OFFBOARD, 0)

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK).
BODY_ROLL_RATE_IGNORE, BODY_PITCH_RATE_IGNORE, BODY_YAW_RATE_IGNORE = 1, 2, 4
THRUST_BODY_SET, THROTTLE_IGNORE, ATTITUDE_IGNORE = 32, 64, 128
RATES_AND_THRUST_MASK = ATTITUDE_IGNORE  # the CTBR setpoint
USED_MASK_BITS = (BODY_ROLL_RATE_IGNORE | BODY_PITCH_RATE_IGNORE | BODY_YAW_RATE_IGNORE | THRUST_BODY_SET
                  | THROTTLE_IGNORE | ATTITUDE_IGNORE)  # bits 3 and 4 are unassigned

ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (dis)arming


def custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT / SET_MODE ``custom_mode`` of a PX4 main and sub mode."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def decode_custom_mode(value: int) -> tuple[int, int]:
    """(main, sub) of a PX4 ``custom_mode``."""
    return (int(value) >> 16) & 0xFF, (int(value) >> 24) & 0xFF


def mode_name(mode: tuple[int, int]) -> str:
    """``OFFBOARD``, ``AUTO.LOITER``, ... for a (main, sub) mode."""
    main, sub = mode
    name = MAIN_MODES.get(main, f"main {main}")
    return f"{name}.{AUTO_SUB_MODES.get(sub, sub)}" if main == MAIN_AUTO else name

"""The PX4-like autopilot model (simbridge/autopilot.py) without sockets: modes, arming, offboard rules, failsafe."""

import math

import numpy as np
import pytest
from skydodge.simbridge.autopilot import (
    HOLD,
    LAND,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    OFFBOARD,
    AutopilotConfig,
    Px4Model,
    VehicleState,
)
from skydodge.simbridge.config import WorldConfig
from skydodge.skywire.px4 import custom_mode, decode_custom_mode

RATES_THRUST = 0x80  # SET_ATTITUDE_TARGET: attitude ignored, body rates + thrust used
CUSTOM = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
REST_Z = WorldConfig().airframe.collision_radius_m


def model(**cfg) -> Px4Model:
    w = WorldConfig(action="ctbr", start="ground")
    return Px4Model(AutopilotConfig(**cfg), w.airframe, w.rate_control)


def ground() -> VehicleState:
    return VehicleState(np.array([0.0, 0.0, REST_Z]), np.zeros(3), np.eye(3), np.zeros(3), REST_Z)


def air(z: float = 1.0, vz: float = 0.0) -> VehicleState:
    return VehicleState(np.array([0.0, 0.0, z]), np.array([0.0, 0.0, vz]), np.eye(3), np.zeros(3), REST_Z)


def test_custom_mode_is_px4s_layout():
    # px4_custom_mode.h: a 16-bit reserved field, then main mode (bits 16-23), then sub mode (bits 24-31).
    assert custom_mode(4, 3) == 0x03040000  # AUTO.LOITER (Hold)
    assert custom_mode(6) == 0x00060000  # OFFBOARD
    assert custom_mode(4, 6) == 0x06040000  # AUTO.LAND
    for main, sub in ((1, 0), (7, 0), (4, 2), (255, 255)):
        assert decode_custom_mode(custom_mode(main, sub)) == (main, sub)


def test_boots_landed_disarmed_in_hold_and_the_rotors_stay_off():
    m = model()
    assert (m.mode, m.armed, m.custom_mode) == (HOLD, False, 0x03040000)
    assert m.base_mode & CUSTOM and not m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED
    assert m.control(ground(), 0.0) is None  # disarmed: rotors stopped
    assert m.landed_state == 1  # MAV_LANDED_STATE_ON_GROUND


def test_offboard_needs_a_setpoint_stream():
    m = model()
    assert m.request_mode(CUSTOM, 6, 0, 1.0) == MAV_RESULT_TEMPORARILY_REJECTED  # nothing streamed yet
    assert any("Offboard" in t for _, t in m.texts)
    assert m.setpoint(RATES_THRUST, (0.0, 0.0, 0.0), 0.0, 1.0) is None
    assert m.request_mode(CUSTOM, 6, 0, 1.6) == MAV_RESULT_TEMPORARILY_REJECTED  # 0.6 s old: below 2 Hz
    assert m.request_mode(CUSTOM, 6, 0, 1.4) == MAV_RESULT_ACCEPTED
    assert m.mode == OFFBOARD and m.custom_mode == 0x00060000


def test_modes_that_need_sticks_or_are_not_modelled_are_refused_and_hold_land_accepted():
    m = model()
    for main in (1, 2, 3, 5, 7):  # manual, altitude, position, acro, stabilized: no RC here
        assert m.request_mode(CUSTOM, main, 0, 0.0) == MAV_RESULT_TEMPORARILY_REJECTED
    assert m.request_mode(CUSTOM, 4, 4, 0.0) == MAV_RESULT_DENIED  # mission: not modelled
    assert m.request_mode(0, 6, 0, 0.0) == MAV_RESULT_DENIED  # no custom-mode flag
    assert m.mode == HOLD
    assert m.request_mode(CUSTOM, 4, 6, 0.0) == MAV_RESULT_ACCEPTED and m.mode == LAND
    assert m.request_mode(CUSTOM, 4, 3, 0.0) == MAV_RESULT_ACCEPTED and m.mode == HOLD


def test_arming_rules():
    m = model()
    assert m.arm_disarm(2.0, 0.0, 0.0) == MAV_RESULT_UNSUPPORTED  # param1 neither 0 nor 1, as PX4
    m.land(0.0)
    assert m.arm_disarm(1.0, 0.0, 0.0) == MAV_RESULT_TEMPORARILY_REJECTED  # not in Land
    m.request_mode(CUSTOM, 4, 3, 0.0)
    assert m.arm_disarm(1.0, 0.0, 0.0) == MAV_RESULT_ACCEPTED and m.armed
    assert m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED
    m.control(air(), 0.1)  # now flying
    assert m.arm_disarm(0.0, 0.0, 0.2) == MAV_RESULT_TEMPORARILY_REJECTED and m.armed  # not landed
    assert m.arm_disarm(0.0, 21196.0, 0.2) == MAV_RESULT_ACCEPTED and not m.armed  # forced


def test_setpoints_bad_input_is_rejected_and_the_last_good_one_held():
    m = model()
    assert m.setpoint(RATES_THRUST, (0.1, -0.2, 0.3), 0.6, 0.0) is None
    assert m.setpoint(0x07, (0.0, 0.0, 0.0), 0.5, 0.0) == "type_mask 0x07"  # an attitude setpoint
    assert any("0x07" in t for _, t in m.texts)
    assert m.setpoint(RATES_THRUST | 0x20, (0.0, 0.0, 0.0), 0.5, 0.0).startswith("type_mask")  # thrust_body
    assert m.setpoint(RATES_THRUST, (math.nan, 0.0, 0.0), 0.5, 0.0) == "not finite"
    assert m.setpoint(RATES_THRUST, (0.0, 0.0, 0.0), 1.2, 0.0) == "thrust outside [0, 1]"
    assert m.setpoint(RATES_THRUST, (0.0, 0.0, math.radians(600)), 0.5, 0.0) == "rate past MC_ACRO_*_MAX"
    assert m.setpoint(RATES_THRUST, (0.0, 0.0, math.radians(500)), 0.5, 0.0) is None  # under MC_ACRO_Y_MAX 540
    assert m.stats.setpoints == 2 and sum(m.stats.setpoints_rejected.values()) == 5
    assert m.sp_thrust == 0.5 and m.sp_rates_frd[2] == pytest.approx(math.radians(500))


def test_offboard_setpoint_reaches_the_rate_loop_in_flu():
    m = model()
    m.setpoint(RATES_THRUST, (0.1, 0.2, 0.3), 0.6, 0.0)
    m.request_mode(CUSTOM, 6, 0, 0.0)
    m.arm_disarm(1.0, 0.0, 0.0)
    thrust, rates = m.control(ground(), 0.01)
    assert thrust == 0.6 and rates == pytest.approx([0.1, -0.2, -0.3])  # FRD -> FLU


@pytest.mark.parametrize(("action", "mode", "armed"), [(0, HOLD, True), (5, HOLD, True), (4, LAND, True),
                                                        (3, LAND, True), (7, HOLD, False), (6, HOLD, False)])
def test_offboard_loss_failsafe_after_com_of_loss_t(action, mode, armed):
    m = model(COM_OF_LOSS_T=0.5, COM_OBL_RC_ACT=action)
    m.setpoint(RATES_THRUST, (0.0, 0.0, 0.0), 0.6, 0.0)
    m.request_mode(CUSTOM, 6, 0, 0.0)
    m.arm_disarm(1.0, 0.0, 0.0)
    m.control(air(), 0.49)
    assert m.mode == OFFBOARD and not m.failsafe
    m.control(air(), 0.51)
    assert (m.mode, m.armed, m.failsafe) == (mode, armed, True)
    assert m.stats.mode_changes[-1]["reason"].startswith("failsafe")


def test_hold_holds_and_land_descends_at_mpc_land_speed():
    m = model()
    m.arm_disarm(1.0, 0.0, 0.0)
    hover = 1.0 / WorldConfig().airframe.thrust_to_weight
    thrust, rates = m.control(air(1.0), 0.1)  # Hold in the air: hover thrust, level
    assert thrust == pytest.approx(hover, rel=1e-6) and rates == pytest.approx(np.zeros(3))
    thrust_up, _ = m.control(air(0.5), 0.2)  # below the held point: more thrust
    assert thrust_up > hover
    m.land(0.3)
    thrust_land, _ = m.control(air(1.0, vz=-m.cfg.MPC_LAND_SPEED), 0.4)  # descending at the land speed
    assert thrust_land == pytest.approx(hover, rel=1e-6)


def test_auto_disarm_preflight_and_after_landing():
    m = model(COM_DISARM_PRFLT=1.0, COM_DISARM_LAND=0.5)
    m.arm_disarm(1.0, 0.0, 0.0)
    m.control(ground(), 0.9)
    assert m.armed
    m.control(ground(), 1.1)
    assert not m.armed  # no take-off within COM_DISARM_PRFLT
    m.arm_disarm(1.0, 0.0, 2.0)
    m.control(air(), 2.1)
    m.control(ground(), 3.0)  # landed at 3.0
    m.control(ground(), 3.4)
    assert m.armed
    m.control(ground(), 3.6)
    assert not m.armed and m.stats.took_off


def test_config_validates_px4_ranges():
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        AutopilotConfig(COM_OBL_RC_ACT=8)
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        AutopilotConfig(COM_OF_LOSS_T=-1)
    assert AutopilotConfig().params()["COM_OF_LOSS_T"] == 1.0

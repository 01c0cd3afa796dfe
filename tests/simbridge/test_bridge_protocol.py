"""Wire protocol of the SITL bridge: our encoder/parser against pymavlink, sensor frames and units."""

import numpy as np
import pytest
from skydodge.simbridge import bridge as br
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.rewards import RewardConfig
from skydodge.skywire import frames
from skydodge.skywire import mavlink as mv

from tests.conftest import TEST_SIGNING_KEY

SENSOR = (123456789, 0.1, -0.2, -9.81, 0.01, -0.02, 0.03, 0.21, 0.0, 0.43, 1013.25, 0.0, 12.5, 14.9, 0x1BFF, 0)
STATE = (987654321, [0.9, 0.1, -0.2, 0.3], 0.1, -0.2, 0.3, 473977420, 85455940, 489000, 123, -45, 6, 130, 130,
         10, -20, -1000)
ACT = (5000, [0.5, 0.6, 0.7, 0.8] + [0.0] * 12, 128 | 32, 1)
PRIV = (4166, [float(i) / 7 for i in range(20)], 3)
CASES = [("HIL_SENSOR", SENSOR), ("HIL_STATE_QUATERNION", STATE), ("HIL_ACTUATOR_CONTROLS", ACT),
         ("HEARTBEAT", (2, 0, 32, 0, 4, 3)), ("SKYDODGE_PRIVILEGED", PRIV),
         ("SKYDODGE_EVENT", (41666, 1.5, 2, 1, 0, 1)), ("SKYDODGE_EPISODE", (0, 7, 0, 1, 240, 24, 5, 1)),
         ("HIL_GPS", (100000, 3, 473977420, 85455940, 489000, 100, 100, 250, 200, -150, 10, 32345, 12, 0, 0))]


def _pymavlink(name, values, key=None, timestamp=0, seq=0):
    d = mv.dialect()
    mav = d.MAVLink(None, 1, 1)
    mav.seq = seq
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp
    cls = d.mavlink_map[mv.spec(name).msgid]
    return cls(*values).pack(mav)


@pytest.mark.parametrize("name,values", CASES, ids=[c[0] for c in CASES])
def test_encoder_bytes_equal_pymavlink(name, values):
    enc = mv.Encoder(1, 1)
    assert enc.packer(name)(*values) == _pymavlink(name, values)
    # Keyword packing too (second frame: seq 1).
    sp = mv.spec(name)
    assert enc.pack(name, **dict(zip(sp.fields, values))) == _pymavlink(name, values, seq=1)


def test_signed_frames_equal_pymavlink(monkeypatch):
    key = bytes.fromhex(TEST_SIGNING_KEY)
    monkeypatch.setattr(mv, "signing_timestamp_now", lambda: 0)
    enc = mv.Encoder(1, 1, key)
    enc.sign_timestamp = 1_000_000 - 1
    assert enc.packer("HIL_SENSOR")(*SENSOR) == _pymavlink("HIL_SENSOR", SENSOR, key, 1_000_000)


def test_pymavlink_decodes_our_frames_and_we_decode_theirs():
    d = mv.dialect()
    enc = mv.Encoder(1, 1)
    mav = d.MAVLink(None, 2, 2)
    parser = mv.FrameParser()
    for name, values in CASES:
        ours = enc.packer(name)(*values)
        (m,) = mav.parse_buffer(ours)
        assert m.get_type() == name
        fr = parser.feed(_pymavlink(name, values))
        assert len(fr) == 1 and fr[0].name == name
        decoded = mv.FrameParser.decode(fr[0])
        for f, v in zip(mv.spec(name).fields, values):
            if isinstance(v, list):
                np.testing.assert_allclose(getattr(m, f), v, rtol=1e-6)
                np.testing.assert_allclose(decoded[f], v, rtol=1e-6)
            else:
                assert getattr(m, f) == pytest.approx(v, rel=1e-6)
                assert decoded[f] == pytest.approx(v, rel=1e-6)


def test_parser_skips_and_counts_garbage_and_corruption():
    enc = mv.Encoder(1, 1)
    good = enc.packer("HIL_SENSOR")(*SENSOR)
    bad = bytearray(enc.packer("HIL_SENSOR")(*SENSOR))
    bad[15] ^= 0xFF  # payload byte: CRC no longer matches
    stream = b"\x00\x01garbage\xfd\xfd" + good + bytes(bad) + b"\xfe\x09junk" + good
    p = mv.FrameParser()
    frames_out = []
    for i in range(0, len(stream), 7):  # arbitrary chunking
        frames_out += p.feed(stream[i:i + 7])
    assert [f.name for f in frames_out] == ["HIL_SENSOR", "HIL_SENSOR"]
    assert p.stats.garbage_bytes > 0 and p.stats.crc_errors >= 1
    assert p.stats.frames == 2


def test_parser_enforces_signing():
    key = bytes.fromhex(TEST_SIGNING_KEY)
    other = bytes(32)
    p = mv.FrameParser(key)
    assert p.feed(mv.Encoder(1, 1).packer("HEARTBEAT")(2, 0, 0, 0, 4, 3)) == []
    assert p.stats.unsigned_rejected == 1
    assert p.feed(mv.Encoder(1, 1, other).packer("HEARTBEAT")(2, 0, 0, 0, 4, 3)) == []
    assert p.stats.bad_signatures == 1
    signed = mv.Encoder(1, 1, key).packer("HEARTBEAT")(2, 0, 0, 0, 4, 3)
    assert len(p.feed(signed)) == 1
    assert p.feed(signed) == []  # the same frame again: replayed timestamp
    assert p.stats.replayed == 1


def test_signing_key_parsing(tmp_path):
    assert mv.parse_signing_key(TEST_SIGNING_KEY) == bytes.fromhex(TEST_SIGNING_KEY)
    f = tmp_path / "k"
    f.write_text(TEST_SIGNING_KEY + "\n")
    assert mv.parse_signing_key(str(f)) == bytes.fromhex(TEST_SIGNING_KEY)
    assert mv.parse_signing_key(None) is None
    with pytest.raises(ValueError):
        mv.parse_signing_key("abcd")


def test_mavutil_connection_uses_the_dialect(tmp_path):
    log = tmp_path / "x.tlog"
    enc = mv.Encoder(1, 1)
    log.write_bytes(b"\x00" * 7 + b"\x01" + enc.packer("SKYDODGE_PRIVILEGED")(*PRIV))
    conn = mv.mavutil().mavlink_connection(str(log), dialect="skydodge")
    m = conn.recv_match(type="SKYDODGE_PRIVILEGED")
    assert m is not None and m.gate_index == 3
    assert mv.dialect().WIRE_PROTOCOL_VERSION == "2.0"


@pytest.mark.parametrize("hz", [240, 250, 7, 1000])
def test_time_usec_round_trips_the_step_index(hz):
    steps = np.arange(0, 200_000, 37)
    back = [br.step_of_time_usec(br.time_usec_of_step(int(s), hz), hz) for s in steps]
    assert back == steps.tolist()


def test_sensor_sample_matches_frames_module():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = frames.rpy_to_quat(rng.uniform(-np.pi, np.pi, 3) * [0.5, 0.4, 1.0])
        pos, vel, w, a = (rng.normal(size=3) for _ in range(4))
        s = br.sensor_sample(pos.tolist(), q.tolist(), vel.tolist(), w.tolist(), a.tolist(), 100.0)
        np.testing.assert_allclose(s["accel_frd"], frames.flu_to_frd(frames.specific_force_flu(a, q)), atol=1e-12)
        np.testing.assert_allclose(s["gyro_frd"], frames.flu_to_frd(w), atol=1e-12)
        np.testing.assert_allclose(s["mag_frd"], frames.mag_body_frd_gauss(q), atol=1e-12)
        np.testing.assert_allclose(s["vel_ned"], frames.enu_to_ned(vel), atol=1e-12)
        q_ref = frames.quat_enu_flu_to_ned_frd(q)  # xyzw, w >= 0
        q_got = np.array(s["q_ned_frd_wxyz"])[[1, 2, 3, 0]]
        assert min(np.abs(q_got - q_ref).max(), np.abs(q_got + q_ref).max()) < 1e-12
        assert s["abs_pressure_hpa"] == pytest.approx(float(frames.pressure_hpa_from_altitude_m(100.0 + pos[2])))


def _world(z_m: float):
    from skydodge.simbridge.world import PyBulletWorld

    world = PyBulletWorld(WorldConfig().with_projectiles(False), RewardConfig.for_phase(2))
    world.reset(np.random.default_rng(0), noise=False)
    world.physics.set_state(np.array([0]), np.array([[0.0, 0.0, z_m]]), np.array([[0.0, 0.0, 0.0, 1.0]]),
                            np.zeros((1, 3)), np.zeros((1, 3)))
    return world


def _accel_frd(world):
    ph = world.physics
    return np.array(br.sensor_sample(ph.pos_m[0].tolist(), ph.quat_xyzw[0].tolist(), ph.vel_m_s[0].tolist(),
                                     ph.omega_b_rad_s[0].tolist(), ph.accel_m_s2[0].tolist(), 0.0)["accel_frd"])


def test_hil_sensor_reads_minus_g_at_rest_and_zero_in_free_fall():
    world = _world(world_z := 0.06)  # resting on its collision sphere
    try:
        for _ in range(240):
            world.step_physics(np.zeros((1, 4)), 1)
        assert world.physics.pos_m[0, 2] == pytest.approx(world_z, abs=0.01)
        np.testing.assert_allclose(_accel_frd(world), [0.0, 0.0, -9.81], atol=0.05)
    finally:
        world.close()
    world = _world(3.0)
    try:
        for _ in range(24):  # 0.1 s of free fall, rotors off
            world.step_physics(np.zeros((1, 4)), 1)
        # Only the linear drag acts: |f| = drag * v / m, about 0.2 m/s^2 at ~1 m/s.
        np.testing.assert_allclose(_accel_frd(world), [0.0, 0.0, 0.0], atol=0.25)
        assert world.physics.vel_m_s[0, 2] < -0.9
    finally:
        world.close()


def test_decoded_state_matches_the_in_process_observation():
    """Bridge encode -> pymavlink decode -> companion state == simbridge's obs[:13] (up to the wire's units)."""
    from skydodge.companion.state import StateDecoder
    from skydodge.simbridge.world import PyBulletWorld

    d = mv.dialect()
    world = PyBulletWorld(WorldConfig().with_projectiles(False), RewardConfig.for_phase(2))
    rng = np.random.default_rng(3)
    world.reset(rng)
    mav = d.MAVLink(None, 2, 2)
    dec = StateDecoder()
    b = br.SitlBridge(WorldConfig(), br.BridgeConfig())
    b._sim = world
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    try:
        for step in range(1, 40):
            action = rng.uniform(-0.3, 0.3, (1, 4))
            obs = world.step(action, rng)[0][0]
            t_usec = br.time_usec_of_step(step * world.world.substeps, 240)
            sample = None
            for m in mav.parse_buffer(b._sample_bytes(t_usec)):
                r = dec.on_message(m)
                sample = r if r is not None else sample
            assert sample.tick
            state, why = dec.state(sample, action[0], 50_000)
            assert why == ""
            np.testing.assert_allclose(state[0:3], obs[0:3], atol=0.0051)  # integer cm/s on the wire
            np.testing.assert_allclose(state[3:6], obs[3:6], atol=1e-5)
            np.testing.assert_allclose(state[6:9], obs[6:9], atol=1e-5)
            np.testing.assert_allclose(state[9:13], obs[9:13], atol=1e-6)
    finally:
        world.close()


def test_state_bounds_mirror_the_simulator():
    from skydodge.companion.state import STATE_HIGH
    from skydodge.simbridge.sim import OBS_HIGH, STATE_DIM

    np.testing.assert_array_equal(STATE_HIGH, OBS_HIGH[:STATE_DIM])


def test_non_finite_commands_are_flown_as_rotors_off():
    b = br.SitlBridge(WorldConfig(), br.BridgeConfig())
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    p = mv.FrameParser()
    enc = mv.Encoder(1, 191).packer("HIL_ACTUATOR_CONTROLS")
    t1, t2 = br.time_usec_of_step(1, 240), br.time_usec_of_step(2, 240)
    got = b._take_commands(p.feed(enc(t1, [float("nan"), 0.5, 0.5, 0.5], 128, 1)), t1)
    assert got == ([0.0] * 4, False) and b.stats.bad_commands == 1
    got = b._take_commands(p.feed(enc(t2, [0.5, 0.5, 0.5, 0.5], 128, 1) + enc(t1, [1.0] * 4, 128, 1)), t2)
    assert got == ([0.5] * 4, True) and b.stats.stale_commands == 1


def test_commands_answer_the_sample_they_follow_whatever_clock_stamps_them():
    """PX4's simulators advance once per control message: a client that stamps its own clock is answered by
    order; a time that is a sample's is checked (a resent sample's late answer is stale, a later one's future)."""
    b = br.SitlBridge(WorldConfig(), br.BridgeConfig())
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    p = mv.FrameParser()
    enc = mv.Encoder(1, 191).packer("HIL_ACTUATOR_CONTROLS")
    t5 = br.time_usec_of_step(5, 240)
    for own_clock in (123, 9_876_543_211, t5 + 1):  # PX4's boot clock, far ahead, or just off a sample's time
        assert b._take_commands(p.feed(enc(own_clock, [0.25] * 4, 128, 1)), t5) == ([0.25] * 4, True)
    assert b.stats.own_clock_commands == 3
    assert b._take_commands(p.feed(enc(br.time_usec_of_step(6, 240), [0.25] * 4, 128, 1)), t5) is None
    assert b._take_commands(p.feed(enc(br.time_usec_of_step(4, 240), [0.25] * 4, 128, 1)), t5) is None
    assert b.stats.future_commands == 1 and b.stats.stale_commands == 1


def test_out_of_range_commands_are_clamped_and_counted():
    b = br.SitlBridge(WorldConfig(), br.BridgeConfig())
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    enc = mv.Encoder(1, 191).packer("HIL_ACTUATOR_CONTROLS")
    t1 = br.time_usec_of_step(1, 240)
    got = b._take_commands(mv.FrameParser().feed(enc(t1, [1e30, -5.0, 0.5, 0.5], 128, 1)), t1)
    assert got[1] and b.stats.clamped_commands == 1
    rpm = WorldConfig().airframe.command_to_rpm(np.asarray(got[0]))
    assert rpm[0] == WorldConfig().airframe.max_rpm and rpm[1] == 0.0


def test_hil_gps_at_ten_hertz_as_px4s_ekf2_needs_it():
    """Fix 3D, the world position as lat/lon/alt, NED velocity in cm/s, decoded by pymavlink."""
    world = WorldConfig(start_pos_noise_m=0.0, start_att_noise_deg=0.0, start_vel_noise_m_s=0.0)
    b = br.SitlBridge(world, br.BridgeConfig())
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    from skydodge.simbridge.world import PyBulletWorld

    b._sim = PyBulletWorld(world, RewardConfig.for_phase(2))
    try:
        b._sim.reset(np.random.default_rng(0))
        mav = mv.dialect().MAVLink(None, 2, 2)
        gps = []
        for step in range(48):
            b.stats.steps = step
            gps += [m for m in mav.parse_buffer(b._sample_bytes(br.time_usec_of_step(step, 240)))
                    if m.get_type() == "HIL_GPS"]
        assert len(gps) == 2 and gps[1].time_usec == br.time_usec_of_step(24, 240)  # every 24th step: 10 Hz
        g, pos = gps[0], b._sim.physics.pos_m[0]
        assert g.fix_type == 3 and g.satellites_visible >= 6 and g.eph == g.epv == 100
        c = br.BridgeConfig()
        assert g.lat == round((c.home_lat_deg + np.degrees(pos[1] / br.EARTH_RADIUS_M)) * 1e7)
        assert g.alt == round((c.home_alt_m + pos[2]) * 1000)
        assert (g.vn, g.ve, g.vd) == (0, 0, 0) and g.vel == 0 and g.cog == 65535  # at rest: no course
    finally:
        b._sim.close()
    assert br.BridgeConfig(gps_hz=0).gps_hz == 0


def test_only_the_peers_system_id_is_taken_once_known():
    act = (br.time_usec_of_step(1, 240), [0.5] * 4, 128, 1)
    ours = mv.Encoder(1, 191).packer("HIL_ACTUATOR_CONTROLS")(*act)
    spoof = mv.Encoder(7, 191).packer("HIL_ACTUATOR_CONTROLS")(*act[:1], [1.0] * 4, 128, 1)
    peer = mv.PeerFilter()
    frames = peer.keep(mv.FrameParser().feed(ours + spoof + ours))
    assert [f.system_id for f in frames] == [1, 1] and peer.foreign == 1 and peer.system_id == 1
    assert mv.PeerFilter().keep([]) == []

"""The companion loop without a bridge: ticks, zero-order hold, privileged gating, failsafes, timeouts."""

import numpy as np
import pytest
from skydodge.companion.app import EXIT_LINK_LOST, Companion
from skydodge.companion.config import CompanionConfig
from skydodge.companion.failsafe import Failsafe
from skydodge.companion.link import LinkClosed
from skydodge.skywire import mavlink as mv
from skydodge.skywire.config import ConfigError, build_config


class FakePolicy:
    def __init__(self, privileged=True, needs_camera=False, action=(0.5, -0.5, 0.0, 1.0)):
        self.privileged, self.needs_camera = privileged, needs_camera
        self.action = np.asarray(action)
        self.calls, self.resets = [], 0

    def reset(self):
        self.resets += 1

    def act(self, state, privileged, frame):
        self.calls.append((state.copy(), None if privileged is None else privileged.copy(), frame))
        return self.action


def _msgs(step, tick=True, state=True, priv=True, episode=False):
    """pymavlink messages the bridge would send for physics step ``step``."""
    d = mv.dialect()
    enc = mv.Encoder(1, 1)
    t = (step * 1_000_000 + 120) // 240
    data = b""
    if episode:
        data += enc.packer("SKYDODGE_EPISODE")(t, 7, 0, 0, 240, 24, 5, 1)
    if priv and tick:
        data += enc.packer("SKYDODGE_PRIVILEGED")(t, [0.1] * 20, 0)
    if state:
        data += enc.packer("HIL_STATE_QUATERNION")(t, [1, 0, 0, 0], 0, 0, 0, 0, 0, 1000, 100, -200, 0, 0, 0, 0, 0, 0)
    data += enc.packer("HIL_SENSOR")(t, 0, 0, -9.81, 0.1, 0.2, 0.3, 0.2, 0, 0.4, 1000, 0, 10, 15, 0x1BFF, 0)
    return d.MAVLink(None, 9, 9).parse_buffer(data)


def _answers(comp, msgs):
    out = b"".join(comp.handle(m) for m in msgs)
    return [mv.FrameParser.decode(f) for f in mv.FrameParser().feed(out)]


def test_ticks_hold_and_state_decoding():
    pol = FakePolicy()
    comp = Companion(CompanionConfig(), policy=pol)
    (a0,) = _answers(comp, _msgs(0, episode=True))
    assert pol.resets == 1 and len(pol.calls) == 1
    state, priv, _ = pol.calls[0]
    # v: NED (1.0, -2.0, 0) m/s -> ENU (-2.0, 1.0, 0); gyro FRD (0.1, 0.2, 0.3) -> FLU (0.1, -0.2, -0.3).
    np.testing.assert_allclose(state[:6], [-2.0, 1.0, 0.0, 0.1, -0.2, -0.3], atol=1e-6)
    # Attitude NED<-FRD identity = nose north: ENU yaw +90 deg.
    np.testing.assert_allclose(state[6:9], [0.0, 0.0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(state[9:13], 0.0)
    np.testing.assert_allclose(priv, 0.1, atol=1e-7)
    h = CompanionConfig().hover_command
    np.testing.assert_allclose(a0["controls"][:4], h + pol.action * (1 - h), atol=1e-6)
    assert a0["mode"] & mv.enum_value("MAV_MODE_FLAG_SAFETY_ARMED") and a0["flags"] == 1
    for step in range(1, 10):  # zero-order hold between ticks, one answer per sample
        (a,) = _answers(comp, _msgs(step, tick=False))
        assert a["controls"] == a0["controls"] and a["time_usec"] == (step * 1_000_000 + 120) // 240
    assert len(pol.calls) == 1
    _answers(comp, _msgs(10))
    assert len(pol.calls) == 2
    np.testing.assert_allclose(pol.calls[1][0][9:13], pol.action, atol=1e-6)  # previous action in the state


def test_privileged_vector_only_for_privileged_runtimes():
    pol = FakePolicy(privileged=False)
    comp = Companion(CompanionConfig(), policy=pol)
    _answers(comp, _msgs(0, episode=True))
    assert pol.calls[0][1] is None


@pytest.mark.parametrize("what", ["state", "priv"])
def test_missing_inputs_trigger_the_failsafe(what):
    pol = FakePolicy()
    comp = Companion(CompanionConfig(failsafe="cut"), policy=pol)
    (a,) = _answers(comp, _msgs(0, episode=True, state=what != "state", priv=what != "priv"))
    assert pol.calls == [] and comp.failsafe.active
    assert a["controls"][:4] == [0.0] * 4 and not a["mode"] & mv.enum_value("MAV_MODE_FLAG_SAFETY_ARMED")
    # Inputs back at the next tick: the failsafe clears.
    _answers(comp, _msgs(10))
    assert not comp.failsafe.active and len(pol.calls) == 1


def test_vision_policy_without_camera_is_refused():
    comp = Companion(CompanionConfig(), policy=FakePolicy(needs_camera=True))
    with pytest.raises(ValueError, match="camera"):
        comp.open()


def test_hover_failsafe_command():
    u, armed = Failsafe("hover", 2 / 3).command()
    assert armed and u == (2 / 3,) * 4
    with pytest.raises(ValueError):
        Failsafe("land", 0.5)


def test_bad_policy_output_is_not_flown():
    comp = Companion(CompanionConfig(), policy=FakePolicy(action=(np.nan, 0, 0, 0)))
    (a,) = _answers(comp, _msgs(0, episode=True))
    assert comp.failsafe.active and a["controls"][:4] == [0.0] * 4


class SilentLink:
    """A link on which nothing arrives after ``n`` samples."""

    def __init__(self, msgs):
        self.queue = list(msgs)
        self.sent = []
        self.bad_data = self.messages_in = 0

    def recv(self, timeout):
        if self.queue:
            return [self.queue.pop(0)]
        import time

        time.sleep(timeout)
        return []

    def send(self, data):
        self.sent.append(data)

    def signing_stats(self):
        return {}

    def framing_stats(self):
        return {}

    def close(self):
        pass


def test_imu_silence_commands_the_safe_action_then_gives_up():
    cfg = CompanionConfig(imu_timeout_s=0.05, link_timeout_s=0.3, failsafe="cut", failsafe_period_s=0.01)
    link = SilentLink(_msgs(0, episode=True))
    comp = Companion(cfg, policy=FakePolicy(), link=link)
    assert comp.run() == EXIT_LINK_LOST
    assert comp.failsafe.by_reason.get("no IMU") == 1
    frames = [f for data in link.sent for f in mv.FrameParser().feed(data) if f.name == "HIL_ACTUATOR_CONTROLS"]
    decoded = [mv.FrameParser.decode(f) for f in frames]
    assert decoded[0]["mode"] & mv.enum_value("MAV_MODE_FLAG_SAFETY_ARMED")  # flying before the silence
    assert len(decoded) > 5 and all(d["controls"][:4] == [0.0] * 4 for d in decoded[1:])
    assert "link lost" in comp.exit_reason


def test_link_closed_after_run_end_is_a_clean_exit():
    class Closing(SilentLink):
        def recv(self, timeout):
            if self.queue:
                return [self.queue.pop(0)]
            raise LinkClosed("peer hung up")

    d = mv.dialect()
    end = d.MAVLink(None, 9, 9).parse_buffer(mv.Encoder(1, 1).packer("SKYDODGE_EVENT")(0, 0, 0, 6, 0, 0))
    comp = Companion(CompanionConfig(exit_on_run_end=False), policy=FakePolicy(), link=Closing(end))
    assert comp.run() == 0 and comp.run_ended


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="ctrl_hz"):
        build_config(CompanionConfig, {"ctrl_hz": 7})
    with pytest.raises(ConfigError, match="failsafe"):
        build_config(CompanionConfig, {"failsafe": "land"})
    assert CompanionConfig().connect.startswith("tcp:127.0.0.1:")


class NoFrames:
    frames = 0

    def frame_for(self, time_usec, timeout_s, max_age_usec):
        return None

    def poll(self):
        pass

    def close(self):
        pass


def test_vision_tick_without_a_frame_is_a_failsafe():
    pol = FakePolicy(privileged=False, needs_camera=True)
    comp = Companion(CompanionConfig(camera="sim:tcp:127.0.0.1:1", failsafe="hover"), policy=pol)
    comp.camera = NoFrames()
    (a,) = _answers(comp, _msgs(0, episode=True))
    assert pol.calls == [] and comp.failsafe.by_reason == {"no camera frame": 1}
    h = CompanionConfig().hover_command
    np.testing.assert_allclose(a["controls"][:4], [h] * 4, atol=1e-6)  # hover failsafe, armed
    assert a["mode"] & mv.enum_value("MAV_MODE_FLAG_SAFETY_ARMED")


class SlowFrames:
    """A camera whose frame arrives ``wait_s`` after it is asked for."""

    frames = 0

    def __init__(self, wait_s):
        self.wait_s = wait_s

    def frame_for(self, time_usec, timeout_s, max_age_usec):
        import time

        time.sleep(self.wait_s)
        return np.zeros((120, 160, 3), np.uint8)


def test_tick_time_is_compute_and_the_frame_wait_is_reported_apart():
    pol = FakePolicy(privileged=False, needs_camera=True)
    comp = Companion(CompanionConfig(camera="sim:tcp:127.0.0.1:1"), policy=pol)
    comp.camera = SlowFrames(0.02)
    for step in range(0, 50, 10):
        _answers(comp, _msgs(step, episode=step == 0))
    assert len(pol.calls) == 5
    s = comp.stats()
    assert s["frame_wait_ms"]["n"] == 4 and s["frame_wait_ms"]["p50"] >= 20.0
    assert s["tick_ms"]["n"] == 4 and s["tick_ms"]["max"] < 20.0


def test_opencv_file_source_and_sim_stream_frames(tmp_path):
    import socket

    import cv2
    from skydodge.companion.camera import open_camera
    from skydodge.skywire.camera_stream import FrameHeader, encode_frame

    path = tmp_path / "v.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    for i in range(3):
        vw.write(np.full((24, 32, 3), 40 * i, np.uint8))
    vw.release()
    cam = open_camera(str(path))
    f = cam.frame_for(1000, 0.1, 0)
    assert f.rgb.shape == (24, 32, 3) and f.time_usec == 1000
    cam.close()
    # The sim stream: header round trip and a frame served over loopback.
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    data = encode_frame(rgb, 41667, 5)
    hdr, hlen = FrameHeader.unpack(data)
    assert (hdr.time_usec, hdr.frame_id, hdr.width, hdr.height, hdr.encoding, hlen) == (41667, 5, 160, 120, 0, 32)
    srv = socket.create_server(("127.0.0.1", 0))
    cam = open_camera(f"sim:tcp:127.0.0.1:{srv.getsockname()[1]}")
    conn, _ = srv.accept()
    smooth = np.stack([*np.meshgrid(np.arange(160), np.arange(120)), np.full((120, 160), 99)], -1).astype(np.uint8)
    conn.sendall(data + encode_frame(smooth, 83333, 6, jpeg_quality=90))
    f = cam.frame_for(41667, 1.0, 0)
    assert f is not None and f.frame_id == 5 and np.array_equal(f.rgb, rgb)
    f = cam.frame_for(83333, 1.0, 0)
    assert f.frame_id == 6 and np.abs(f.rgb.astype(int) - smooth).mean() < 3  # JPEG: lossy
    assert cam.frame_for(125000, 0.05, 100_000) is f  # none newer: the newest within max age
    assert cam.frame_for(300000, 0.05, 100_000) is None  # too old
    cam.close()
    conn.close()
    srv.close()


def test_flight_controller_messages_decode_like_sitl():
    """A real FC's EKF/IMU messages (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, HIGHRES_IMU) give the same state."""
    from skydodge.companion.state import StateDecoder

    d = mv.dialect()
    enc = mv.Encoder(1, 1)
    t_ms = 1000
    data = (enc.packer("ATTITUDE_QUATERNION")(t_ms, 1, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])
            + enc.packer("LOCAL_POSITION_NED")(t_ms, 0, 0, 0, 1.0, -2.0, 0.0)
            + enc.packer("HIGHRES_IMU")(t_ms * 1000, 0, 0, -9.81, 0.1, 0.2, 0.3, 0.2, 0, 0.4, 1000, 0, 10, 15,
                                        0x1FFF, 0))
    dec = StateDecoder()
    sample = [r for m in d.MAVLink(None, 9, 9).parse_buffer(data) if (r := dec.on_message(m)) is not None][-1]
    state, why = dec.state(sample, np.zeros(4), 50_000)
    assert why == "" and sample.tick
    np.testing.assert_allclose(state[:9], [-2.0, 1.0, 0.0, 0.1, -0.2, -0.3, 0.0, 0.0, np.pi / 2], atol=1e-6)


class PollLink(SilentLink):
    """A link whose message arrives at the ``ready_at``-th call to recv; records the timeouts asked for."""

    def __init__(self, msgs, ready_at):
        super().__init__(msgs)
        self.timeouts, self.ready_at = [], ready_at

    def recv(self, timeout):
        self.timeouts.append(timeout)
        if len(self.timeouts) >= self.ready_at and self.queue:
            return [self.queue.pop(0)]
        return []


@pytest.mark.parametrize("spin_s", [0.0, 0.5])
def test_spin_polls_before_it_blocks(spin_s):
    link = PollLink(_msgs(0, episode=True)[:1], ready_at=3)
    comp = Companion(CompanionConfig(spin_s=spin_s), policy=FakePolicy(), link=link)
    msgs = comp._recv(1.0)
    if spin_s:
        assert len(msgs) == 1 and link.timeouts == [0.0, 0.0, 0.0]  # found while polling, never blocked
    else:
        assert msgs == [] and link.timeouts == [1.0]  # blocks at once


def test_spin_gives_up_after_its_budget_and_blocks_for_the_rest():
    link = PollLink([], ready_at=1)
    comp = Companion(CompanionConfig(spin_s=0.01), policy=FakePolicy(), link=link)
    assert comp._recv(0.5) == []
    assert set(link.timeouts[:-1]) == {0.0} and link.timeouts[-1] == pytest.approx(0.49)


class WarmPolicy(FakePolicy):
    """Records when the companion warms it up (between which answers) and takes ``warm_s`` to do so."""

    def __init__(self, warm_s=0.0):
        super().__init__()
        self.warm_s, self.warm_at = warm_s, []

    def warm(self):
        import time

        self.warm_at.append(len(self.calls))
        time.sleep(self.warm_s)


class ListLink(SilentLink):
    """The bridge's messages step by step (one batch per recv); ``pending`` says whether the next
    batch is already waiting (``waiting``)."""

    def __init__(self, batches, waiting=False):
        super().__init__(batches)
        self.waiting = waiting

    def recv(self, timeout):
        if not self.queue:
            raise LinkClosed("end of the list")
        return self.queue.pop(0)

    def pending(self):
        return self.waiting and bool(self.queue)


def _flight(steps, episode_end_before=()):
    """Per physics step, the bridge's batch; ticks every 10 steps. ``episode_end_before``: steps
    preceded by a batch of their own holding only an episode-end event (the bridge sends it as
    soon as physics ends an episode, and the next sample only after the world's reset)."""
    d, enc = mv.dialect(), mv.Encoder(1, 1)
    batches = []
    for step in range(steps):
        if step in episode_end_before:
            data = enc.packer("SKYDODGE_EVENT")(step * 1_000_000 // 240, 1.0, 0, d.SKYDODGE_EVENT_EPISODE_END, 0, 1)
            batches.append(d.MAVLink(None, 9, 9).parse_buffer(data))
        batches.append(_msgs(step, tick=step % 10 == 0, episode=step == 0))
    return batches


@pytest.mark.parametrize("warm", [True, False])
def test_the_policy_is_warmed_up_right_after_the_sample_before_each_tick(warm):
    pol = WarmPolicy()
    comp = Companion(CompanionConfig(warm_before_tick=warm), policy=pol, link=ListLink(_flight(31)))
    comp.run()
    assert len(pol.calls) == 4  # ticks at steps 0, 10, 20, 30
    # after the answers to steps 9, 19 and 29: 1, 2 and 3 ticks flown by then
    assert pol.warm_at == ([1, 2, 3] if warm else [])
    st = comp.stats()["warm_before_tick"]
    assert (st["runs"], st["late"]) == (3, 0) if warm else st is None


class TimeoutsLink(ListLink):
    """A ListLink that records the timeout of every recv."""

    def __init__(self, batches):
        super().__init__(batches)
        self.timeouts = []

    def recv(self, timeout):
        self.timeouts.append(timeout)
        return super().recv(timeout)


def _zero_timeouts(spin_before_tick_s, cores, monkeypatch):
    """How many recv(0.0) a 31-step flight makes: a busy poll starts with one, a blocking wait does not."""
    monkeypatch.setattr("skydodge.companion.app.os.cpu_count", lambda: cores)
    link = TimeoutsLink(_flight(31))
    Companion(CompanionConfig(spin_before_tick_s=spin_before_tick_s), policy=WarmPolicy(), link=link).run()
    return link.timeouts.count(0.0)


def test_after_a_warm_up_the_wait_for_the_tick_polls_busy(monkeypatch):
    # the three warm-ups (before steps 10, 20 and 30) each start a poll; the rest is the same
    assert _zero_timeouts(0.02, 2, monkeypatch) == _zero_timeouts(0.0, 2, monkeypatch) + 3


def test_no_busy_poll_before_the_tick_on_one_core(monkeypatch):
    # the bridge would need the only core the companion spins on
    assert _zero_timeouts(0.02, 1, monkeypatch) == _zero_timeouts(0.0, 1, monkeypatch)


class PollTimesLink(SilentLink):
    """A SilentLink that notes when each busy poll (recv(0.0)) comes."""

    def __init__(self, msgs):
        super().__init__(msgs)
        self.poll_times = []

    def recv(self, timeout):
        import time

        if timeout == 0.0:
            self.poll_times.append(time.perf_counter())
        return super().recv(timeout)

    def pending(self):
        return False


def test_a_silent_bridge_after_the_sample_before_a_tick_is_not_polled_for_long():
    link = PollTimesLink([m for b in _flight(10) for m in b])  # ends on the sample before step 10's tick
    comp = Companion(CompanionConfig(spin_before_tick_s=0.02, imu_timeout_s=0.1, link_timeout_s=0.4),
                     policy=WarmPolicy(), link=link)
    assert comp.run() == EXIT_LINK_LOST  # after 0.4 s of silence
    polls = link.poll_times
    assert len(polls) > 10 and polls[-1] - polls[0] < 0.1  # polled for its 20 ms, then blocked


def test_a_tick_whose_sample_waited_for_the_warm_up_counts_it():
    on_time = Companion(CompanionConfig(), policy=WarmPolicy(0.02), link=ListLink(_flight(21)))
    on_time.run()
    late = Companion(CompanionConfig(), policy=WarmPolicy(0.02), link=ListLink(_flight(21), waiting=True))
    late.run()
    assert on_time.stats()["tick_ms"]["max"] < 20.0
    assert late.warm_late == 2 and late.ticks == 3
    assert sorted(late.timer.durations)[-2] >= 0.02  # the two ticks after a late warm-up


def test_an_event_waiting_after_the_warm_up_is_handled_and_does_not_make_it_late():
    pol = WarmPolicy(0.02)
    comp = Companion(CompanionConfig(), policy=pol, link=ListLink(_flight(21, episode_end_before=(10,)),
                                                                  waiting=True))
    comp.run()
    assert comp.events["episode_end"] == 1  # read right after the warm-up, then handled
    assert comp.warm_late == 1 and comp.ticks == 3  # only the warm-up before step 20 met its sample waiting
    assert sorted(comp.timer.durations)[-2] < 0.02 <= max(comp.timer.durations)

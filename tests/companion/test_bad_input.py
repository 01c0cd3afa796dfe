"""Inputs that used to crash the companion: each is now a logged, counted event and the configured failsafe."""

import socket

import numpy as np
import pytest
from skydodge.companion.app import EXIT_SETUP, Companion, run_companion
from skydodge.companion.camera import SimStreamCamera
from skydodge.companion.config import CompanionConfig
from skydodge.companion.runtime import ModelFileError, OnnxModel, image_tensor
from skydodge.skywire import camera_stream as cs
from skydodge.skywire import mavlink as mv
from skydodge.skywire.config import ConfigError, build_config, read_mapping

from tests.companion.test_companion import FakePolicy, _answers


def _msgs(step, q=(1.0, 0.0, 0.0, 0.0), v_cm_s=(100, -200, 0), gyro=(0.1, 0.2, 0.3), episode=False):
    d = mv.dialect()
    enc = mv.Encoder(1, 1)
    t = (step * 1_000_000 + 120) // 240
    data = enc.packer("SKYDODGE_EPISODE")(t, 7, 0, 0, 240, 24, 5, 1) if episode else b""
    data += enc.packer("SKYDODGE_PRIVILEGED")(t, [0.1] * 20, 0)
    data += enc.packer("HIL_STATE_QUATERNION")(t, list(q), 0, 0, 0, 0, 0, 1000, *v_cm_s, 0, 0, 0, 0, 0, 0)
    data += enc.packer("HIL_SENSOR")(t, 0, 0, -9.81, *gyro, 0.2, 0, 0.4, 1000, 0, 10, 15, 0x1BFF, 0)
    return d.MAVLink(None, 9, 9).parse_buffer(data)


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 0.0), (3.0, 0.0, 0.0, 0.0),
                               (float("inf"), 0.0, 0.0, 1.0)], ids=["zero", "nan", "far-from-unit", "inf"])
def test_a_bad_quaternion_is_counted_and_the_last_good_attitude_held(q):
    pol = FakePolicy()
    comp = Companion(CompanionConfig(), policy=pol)
    _answers(comp, _msgs(0, episode=True))
    _answers(comp, _msgs(10, q=q))  # one bad sample: the next tick still flies on the held estimate
    assert comp.decoder.bad_data == {"attitude": 1} and not comp.failsafe.active and len(pol.calls) == 2
    np.testing.assert_allclose(pol.calls[1][0][6:9], pol.calls[0][0][6:9])
    assert comp.stats()["bad_values"] == {"attitude": 1}


def test_a_bad_first_quaternion_is_a_stale_estimate_not_a_crash():
    pol = FakePolicy()
    comp = Companion(CompanionConfig(), policy=pol)
    (a,) = _answers(comp, _msgs(0, q=(0.0, 0.0, 0.0, 0.0), episode=True))
    assert comp.failsafe.active and "stale state" in comp.failsafe.reason and pol.calls == []
    assert a["controls"][:4] == [0.0] * 4


def test_a_held_estimate_goes_stale_and_then_the_failsafe_takes_over():
    pol = FakePolicy()
    comp = Companion(CompanionConfig(state_max_age_s=0.05), policy=pol)
    _answers(comp, _msgs(0, episode=True))
    for step in range(1, 30):  # 120 ms of NaN velocities: held for 50 ms, then the failsafe
        _answers(comp, _msgs(step, v_cm_s=(0, 0, 0), q=(float("nan"),) * 4))
    assert comp.failsafe.active and "attitude estimate is" in comp.failsafe.reason
    assert comp.decoder.bad_data["attitude"] == 29


def test_non_finite_gyro_is_counted_and_the_last_good_rate_used():
    pol = FakePolicy()
    comp = Companion(CompanionConfig(), policy=pol)
    _answers(comp, _msgs(0, episode=True))
    _answers(comp, _msgs(10, gyro=(float("nan"), 0.0, 0.0)))
    assert comp.decoder.bad_data == {"gyro": 1}
    np.testing.assert_allclose(pol.calls[1][0][3:6], pol.calls[0][0][3:6])


def test_an_estimate_from_the_past_is_refused_but_a_restarted_clock_is_taken():
    from skydodge.companion.state import StateDecoder

    d = mv.dialect()
    enc = mv.Encoder(1, 1)
    dec = StateDecoder()
    for t_ms in (5_000, 4_990, 5_010, 200):  # reordered by 10 ms: refused; back by 4.8 s: a reboot
        data = enc.packer("ATTITUDE_QUATERNION")(t_ms, 1, 0, 0, 0, 0, 0, 0, [0] * 4)
        for m in d.MAVLink(None, 9, 9).parse_buffer(data):
            dec.on_message(m)
    assert dec.bad_data == {"attitude_time": 1} and dec.attitude[0] == 200_000


def test_a_stage_that_raises_is_a_counted_failsafe_not_a_crash():
    class Broken(FakePolicy):
        def act(self, state, privileged, frame):
            raise IndexError("deep inside a stage")

    comp = Companion(CompanionConfig(), policy=Broken())
    (a,) = _answers(comp, _msgs(0, episode=True))
    assert comp.failsafe.active and "tick error: IndexError" in comp.failsafe.reason
    assert comp.tick_errors == 1 and a["controls"][:4] == [0.0] * 4


def test_a_zero_sized_frame_is_refused():
    with pytest.raises(ValueError, match="RGB frame"):
        image_tensor(np.zeros((0, 0, 3), np.uint8))


# --- the camera stream ----------------------------------------------------------------------------------

def _frame(fid=0, w=8, h=6):
    return cs.encode_frame(np.full((h, w, 3), fid, np.uint8), 1000 * fid, fid)


def _header(**kw):
    f = dict(magic=cs.MAGIC, version=cs.VERSION, hlen=cs.HEADER_LEN, t=0, fid=0, w=8, h=6, enc=0, plen=8 * 6 * 3)
    f.update(kw)
    return cs.HEADER.pack(f["magic"], f["version"], f["hlen"], f["t"], f["fid"], f["w"], f["h"], f["enc"], 0, 0,
                          f["plen"])


BAD_FRAMES = {
    "bad magic": _header(magic=b"XXXX") + bytes(144),
    "unknown version": _header(version=9) + bytes(144),
    "payload 2^32-1": _header(plen=2**32 - 1),
    "rgb size mismatch": _header(plen=100) + bytes(100),
    "zero size": _header(w=0, h=0, plen=0),
    "huge size": _header(w=60000, h=60000, plen=60000 * 60000 * 3 % 2**32),
    "jpeg that does not decode": _header(enc=1, plen=50) + b"\xff\xd8" + bytes(48),
}


@pytest.mark.parametrize("name", sorted(BAD_FRAMES))
def test_the_stream_skips_a_bad_frame_and_resynchronises_on_the_next(name):
    reader = cs.FrameReader(None)
    out = reader.feed(_frame(1) + BAD_FRAMES[name] + _frame(2))
    assert [h.frame_id for h, _ in out] == [1, 2]
    assert sum(reader.errors.values()) >= 1


def test_a_burst_is_bounded_and_the_newest_frames_kept():
    a, b = socket.socketpair()
    try:
        b.setblocking(False)
        reader = cs.FrameReader(b, keep=3)
        a.sendall(b"".join(_frame(i) for i in range(50)))
        out = reader.poll()
        assert [h.frame_id for h, _ in out] == [47, 48, 49] and reader.errors["dropped_frames"] == 47
        assert len(reader._buf) < cs.HEADER_LEN + 8 * 6 * 3
    finally:
        a.close()
        b.close()


def test_half_a_frame_then_close_is_a_lost_camera_not_a_crash():
    a, b = socket.socketpair()
    cam = SimStreamCamera("sim", 0)
    b.setblocking(False)
    cam.sock, cam.reader = b, cs.FrameReader(b)
    a.sendall(_frame(1) + _frame(2)[:20])
    a.close()
    cam.poll()
    assert cam.closed and cam.latest.frame_id == 1 and cam.errors["closed"] == 1
    assert cam.frame_for(10**9, 0.01, 10**9).frame_id == 1  # the frames it has; nothing newer will come
    cam.poll()  # and polling again does not raise
    b.close()


# --- bad input on the command line and in files ---------------------------------------------------------

@pytest.mark.parametrize("key,why", [("", "empty signing key"), ("abcd", "32 bytes"), ("z" * 64, "64 hex"),
                                     ("a" * 63, "64 hex"), ("/no/such/key", "no file")])
def test_a_malformed_signing_key_is_a_config_error_that_does_not_echo_it(key, why):
    with pytest.raises(ConfigError, match=why) as err:
        build_config(CompanionConfig, {"signing_key": key})
    if why != "no file":  # a path is no secret; a key, even a malformed one, is never echoed
        assert not key or key not in str(err.value)


def test_malformed_yaml_is_one_config_error(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("physics_hz: [240,\n")
    with pytest.raises(ConfigError, match=r"c.yaml: not valid YAML \(line 2"):
        read_mapping(bad)
    (tmp_path / "c.json").write_text("{nope")
    with pytest.raises(ConfigError, match="not valid JSON"):
        read_mapping(tmp_path / "c.json")


def test_a_truncated_graph_names_itself(tmp_path, teacher_zoo):
    path = tmp_path / "teacher.onnx"
    path.write_bytes((teacher_zoo / "teacher.onnx").read_bytes()[:500])
    with pytest.raises(ModelFileError, match=f"model teacher.onnx in {tmp_path} is corrupt or truncated"):
        OnnxModel(path)


@pytest.mark.parametrize("field", ["stats_json", "tlog"])
def test_an_unwritable_output_is_refused_before_anything_flies(tmp_path, field):
    code, stats = run_companion(CompanionConfig(**{field: str(tmp_path / "no" / "such" / "dir" / "x")}))
    assert code == EXIT_SETUP and "no folder" in stats["exit_reason"]
    assert not (tmp_path / "no").exists()  # and no folder was made for it

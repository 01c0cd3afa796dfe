"""Property-based tests of what reads bytes from outside: the MAVLink frame parser, the camera stream
decoder and the config loader. They never raise anything but their own error type, never allocate past
their bounds, and find the next valid frame after garbage."""

import json

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from skydodge.skywire import camera_stream as cs
from skydodge.skywire import mavlink as mv
from skydodge.skywire.config import ConfigError, read_mapping

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
_enc = mv.Encoder(1, 191)
_act = _enc.packer("HIL_ACTUATOR_CONTROLS")
VALID_MAV = _act(4167, [0.5] * 4, 128, 1)
VALID_CAM = cs.encode_frame(np.full((6, 8, 3), 7, np.uint8), 1234, 3)


def _mutate(data: bytes, flips: list[tuple[int, int]]) -> bytes:
    b = bytearray(data)
    for pos, val in flips:
        b[pos % len(b)] = val
    return bytes(b)


@FUZZ
@given(st.binary(max_size=600))
def test_mavlink_parser_survives_garbage_and_finds_the_next_frame(garbage):
    p = mv.FrameParser()
    p.feed(garbage)
    # Bytes that a CRC rejects are never waited for past the next frame's start: feed the frame, then more.
    frames = p.feed(VALID_MAV * 3)
    names = [f.name for f in frames]
    assert names.count("HIL_ACTUATOR_CONTROLS") >= 2  # a half-frame claim in the garbage may cost one frame


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=8))
def test_mavlink_parser_on_mutated_frames(flips):
    p = mv.FrameParser()
    p.feed(_mutate(VALID_MAV, flips))
    assert any(f.name == "HIL_ACTUATOR_CONTROLS" for f in p.feed(VALID_MAV * 3))


@FUZZ
@given(st.binary(max_size=400).filter(lambda b: cs.MAGIC not in b))
def test_camera_decoder_skips_garbage_and_decodes_the_next_frame(garbage):
    r = cs.FrameReader(None)
    r.feed(garbage)
    out = r.feed(VALID_CAM)
    assert [h.frame_id for h, _ in out] == [3] and len(r._buf) == 0


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 31), st.integers(0, 255)), min_size=1, max_size=6))
def test_camera_decoder_on_mutated_headers_never_raises_nor_allocates_past_its_bound(flips):
    r = cs.FrameReader(None)
    frames = r.feed(_mutate(VALID_CAM[:cs.HEADER_LEN], flips) + VALID_CAM[cs.HEADER_LEN:])
    for hdr, rgb in frames:
        assert rgb.shape == (hdr.height, hdr.width, 3) and rgb.nbytes <= 3 * cs.MAX_SIDE_PX ** 2
    assert len(r._buf) <= cs.HEADER_LEN + len(VALID_CAM)


@FUZZ
@given(st.text(max_size=300))
def test_config_loader_raises_only_config_errors(tmp_path_factory, text):
    d = tmp_path_factory.mktemp("cfg")
    for name in ("c.yaml", "c.json"):
        (d / name).write_text(text)
        try:
            out = read_mapping(d / name)
        except ConfigError:
            continue
        assert isinstance(out, dict)
        json.dumps(out, default=str)


def test_a_fake_header_claiming_a_long_payload_does_not_hold_the_next_frame():
    """Bytes that a CRC would reject are not waited for: the frame after them comes out at once."""
    p = mv.FrameParser()
    fake_255 = bytes([0xFD, 255, 0, 0, 0, 1, 1, 0x71, 0, 0])  # 255 bytes of an id that has 39 at most
    assert [f.name for f in p.feed(fake_255 + VALID_MAV)] == ["HIL_ACTUATOR_CONTROLS"]
    fake_known = VALID_MAV[:10]  # a real header whose payload never comes
    assert [f.name for f in p.feed(fake_known + VALID_MAV)] == ["HIL_ACTUATOR_CONTROLS"]
    # A real frame split across reads still waits for its rest.
    assert p.feed(VALID_MAV[:20]) == [] and [f.name for f in p.feed(VALID_MAV[20:])] == ["HIL_ACTUATOR_CONTROLS"]

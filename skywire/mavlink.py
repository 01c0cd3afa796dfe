"""The skydodge MAVLink 2 dialect: generation and registration, a fast codec, and signing.

Dialect
-------
``skywire/skydodge.xml`` includes pymavlink's ``common.xml`` and adds three SITL-only messages
(``SKYDODGE_EPISODE``, ``SKYDODGE_PRIVILEGED``, ``SKYDODGE_EVENT``). :func:`dialect` generates the
Python module with pymavlink's mavgen at first use, into a user cache folder keyed by the hash of
the XML files and pymavlink's version (``$SKYDODGE_CACHE`` or ``$XDG_CACHE_HOME/skydodge`` or
``~/.cache/skydodge``), and registers it as ``pymavlink.dialects.v20.skydodge`` so that
``mavutil.mavlink_connection(device, dialect="skydodge")`` works. Generated code is never
committed or edited. MAVLink 2 only: importing this module sets ``MAVLINK20=1`` for mavutil.

Codec
-----
pymavlink builds a message object per message, which costs tens of microseconds; the lockstep hot
path moves thousands of messages per second. :class:`Encoder` packs frames with precompiled
structs (the dialect's own field order, CRC extras and trailing-zero truncation, so its bytes are
pymavlink's bytes, see the tests), and :class:`FrameParser` splits a byte stream into frames,
checking the CRC and (when a key is set) the signature. It skips garbage byte by byte and counts
everything it drops in :class:`ParserStats`.

Signing (MAVLink 2)
-------------------
A 32-byte secret key; each signed frame carries link id, a 48-bit timestamp (10 µs units since
2015-01-01 UTC) and the first 6 bytes of ``sha256(key + frame)``. With a key set, the parser rejects
unsigned frames, bad signatures, and timestamps that do not increase per (link, system, component)
stream or start more than a minute in the past (replay protection), counting each.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import re
import shutil
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache, lru_cache
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported anywhere: MAVLink 2 dialect modules

log = logging.getLogger(__name__)

DIALECT = "skydodge"
XML_PATH = Path(__file__).with_name("skydodge.xml")
MARKER_V2 = 0xFD
HEADER_LEN = 10
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
SIGNING_REPLAY_WINDOW = 6_000_000  # one minute in 10 µs units

_lock = threading.Lock()
_CRC = struct.Struct("<H")
_CRC_EXTRA_BYTES = [bytes([i]) for i in range(256)]

try:  # pymavlink uses fastcrc too when it is installed
    from fastcrc import crc16 as _fastcrc16

    def crc_x25(data: bytes, crc: int = 0xFFFF) -> int:
        """CRC-16/MCRF4XX, MAVLink's checksum."""
        return _fastcrc16.mcrf4xx(bytes(data), crc)
except ImportError:  # pragma: no cover - pure-python fallback
    def crc_x25(data: bytes, crc: int = 0xFFFF) -> int:
        """CRC-16/MCRF4XX, MAVLink's checksum."""
        for b in data:
            tmp = b ^ (crc & 0xFF)
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
        return crc


# --- dialect generation and registration ------------------------------------------------------------

def cache_dir() -> Path:
    """Where generated dialect code lives (never inside the repository)."""
    base = os.environ.get("SKYDODGE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "skydodge")
    return Path(base) / "mavlink"


def _definition_files() -> list[Path]:
    """Our XML and the pymavlink definitions it includes (common -> standard -> minimal)."""
    import pymavlink

    v20 = Path(pymavlink.__file__).parent / "dialects" / "v20"
    return [XML_PATH] + [v20 / n for n in ("common.xml", "standard.xml", "minimal.xml")]


def dialect_hash() -> str:
    import pymavlink

    h = hashlib.sha256()
    h.update(getattr(pymavlink, "__version__", "").encode())
    for p in _definition_files():
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _generate(out_py: Path) -> None:
    from pymavlink.generator import mavgen

    with tempfile.TemporaryDirectory(prefix="skydodge-mavgen-") as tmp:
        tmp_dir = Path(tmp)
        for p in _definition_files():
            shutil.copyfile(p, tmp_dir / p.name)
        target = tmp_dir / f"{DIALECT}.py"
        opts = mavgen.Opts(str(target), wire_protocol="2.0", language="Python3", validate=False)
        chatter = io.StringIO()
        with contextlib.redirect_stdout(chatter):
            ok = mavgen.mavgen(opts, [str(tmp_dir / XML_PATH.name)])
        if not ok or not target.is_file():
            raise RuntimeError(f"mavgen failed on {XML_PATH}:\n{chatter.getvalue()}")
        out_py.parent.mkdir(parents=True, exist_ok=True)
        staged = out_py.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(target, staged)
        os.replace(staged, out_py)  # atomic: a second process generating at the same time is harmless
    log.info("generated MAVLink dialect %s into %s", DIALECT, out_py)


@lru_cache(maxsize=1)
def dialect() -> ModuleType:
    """The generated ``skydodge`` dialect module, registered with pymavlink (generated on first use)."""
    import importlib.util

    import pymavlink.dialects.v20 as v20

    with _lock:
        name = f"pymavlink.dialects.v20.{DIALECT}"
        if name in sys.modules:
            return sys.modules[name]
        py = cache_dir() / dialect_hash() / f"{DIALECT}.py"
        if not py.is_file():
            try:
                _generate(py)
            except OSError as exc:  # a read-only home: generate into the temp folder instead
                py = Path(tempfile.gettempdir()) / f"skydodge-mavlink-{os.getuid()}" / dialect_hash() / py.name
                log.warning("cannot write the dialect cache (%s); using %s", exc, py.parent)
                if not py.is_file():
                    _generate(py)
        spec = importlib.util.spec_from_file_location(name, py)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        try:
            spec.loader.exec_module(mod)
        except Exception:
            del sys.modules[name]
            raise
        setattr(v20, DIALECT, mod)
        if getattr(mod, "WIRE_PROTOCOL_VERSION", "") != "2.0":
            raise RuntimeError(f"{py} is not a MAVLink 2 module")
        return mod


def mavutil() -> ModuleType:
    """pymavlink's mavutil, set to the skydodge dialect (MAVLink 2)."""
    os.environ["MAVLINK20"] = "1"
    dialect()
    from pymavlink import mavutil as mu

    if mu.current_dialect != DIALECT or getattr(mu.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        mu.set_dialect(DIALECT)
    return mu


def mavlink_connection(device: str, **kwargs: Any):  # noqa: ANN201 - a pymavlink mavfile
    """``mavutil.mavlink_connection`` on the skydodge dialect (tcp:, udpin:, serial, .tlog ...)."""
    return mavutil().mavlink_connection(device, dialect=DIALECT, **kwargs)


# --- signing -------------------------------------------------------------------------------------------

_T = TypeVar("_T")


def poll_then_wait(recv: Callable[[float], list[_T]], timeout_s: float, spin_s: float) -> list[_T]:
    """``recv(0.0)`` over and over (busy) for up to ``spin_s`` until it returns something, then
    ``recv(rest of timeout_s)``: a lockstep peer polling for its answer wakes without the scheduler's
    delay, at the price of a core kept busy; ``spin_s = 0`` is plain ``recv(timeout_s)``."""
    timeout_s = max(0.0, timeout_s)
    spin = min(spin_s, timeout_s)
    if spin > 0.0:
        end = time.perf_counter() + spin
        while True:
            got = recv(0.0)
            if got:
                return got
            if time.perf_counter() >= end:
                break
        timeout_s -= spin
    return recv(timeout_s)


def check_signing_key(spec: str | None) -> str | None:
    """A pydantic validator: the key must parse (a config with a bad key fails when it is built)."""
    parse_signing_key(spec)
    return spec


def parse_signing_key(spec: str | bytes | None) -> bytes | None:
    """A 32-byte secret key from 64 hex characters, or from a file holding them (or 32 raw bytes).

    None means no signing. An empty key is refused: it would silently turn signing off.
    """
    if spec is None:
        return None
    if isinstance(spec, str) and not spec.strip():
        raise ValueError("empty signing key: give 64 hex characters or a file holding them (or no key at all)")
    if isinstance(spec, bytes):
        if len(spec) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(spec)}")
        return spec
    text = spec.strip()
    path = Path(text)
    if len(text) != 64 and path.is_file():
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise ValueError(f"signing key file {path}: {exc.strerror}") from None
        if len(raw) == 32:
            return raw
        text = raw.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        looks_like_path = "/" in text or text.startswith(".")  # a near-miss key is never echoed
        hint = f" (no file {text!r})" if looks_like_path and not path.exists() else ""
        raise ValueError(f"signing key must be 64 hex characters or a file holding them{hint}") from None
    if len(key) != 32:
        raise ValueError(f"a MAVLink signing key is 32 bytes (64 hex characters), got {len(key)} bytes")
    return key


def signing_timestamp_now() -> int:
    """MAVLink signing time: 10 µs units since 2015-01-01 UTC."""
    return int((max(time.time(), SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 100_000)


# --- message layouts -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MessageSpec:
    """Wire layout of one message, read from the generated class."""

    name: str
    msgid: int
    crc_extra: int
    packer: struct.Struct  # wire order, arrays expanded
    fields: tuple[str, ...]  # declaration order (pymavlink's *_encode argument order)
    wire_fields: tuple[str, ...]  # wire order
    wire_lengths: tuple[int, ...]  # array length per wire field (1 for scalars)
    wire_is_array: tuple[bool, ...]
    wire_is_bytes: tuple[bool, ...]

    @property
    def max_payload_len(self) -> int:
        return self.packer.size

    @property
    def crc_extra_byte(self) -> bytes:
        return _CRC_EXTRA_BYTES[self.crc_extra]


@cache
def _specs() -> tuple[dict[str, MessageSpec], dict[int, MessageSpec]]:
    mod = dialect()
    by_name: dict[str, MessageSpec] = {}
    by_id: dict[int, MessageSpec] = {}
    for cls in mod.mavlink_map.values():
        fmt = cls.unpacker.format
        fmt_body = fmt[1:] if fmt[0] in "<>=!@" else fmt
        # One struct token per wire field: "16f" is an array of 16 items, "16s" one char[16] item.
        kinds = re.findall(r"\d*([a-zA-Z?])", fmt_body)
        if len(kinds) != len(cls.ordered_fieldnames):
            raise RuntimeError(f"unexpected struct format {fmt!r} for {cls.msgname}")
        is_bytes = [k == "s" for k in kinds]
        lengths = tuple(int(x) for x in cls.lengths)
        spec = MessageSpec(
            name=cls.msgname, msgid=cls.id, crc_extra=cls.crc_extra, packer=struct.Struct("<" + fmt_body),
            fields=tuple(cls.fieldnames), wire_fields=tuple(cls.ordered_fieldnames), wire_lengths=lengths,
            wire_is_array=tuple(a > 0 and not b for a, b in zip(cls.array_lengths, is_bytes)),
            wire_is_bytes=tuple(is_bytes),
        )
        by_name[spec.name] = spec
        by_id[spec.msgid] = spec
    return by_name, by_id


def spec(name: str) -> MessageSpec:
    try:
        return _specs()[0][name]
    except KeyError:
        raise KeyError(f"no message {name!r} in the {DIALECT} dialect") from None


def spec_by_id(msgid: int) -> MessageSpec | None:
    return _specs()[1].get(msgid)


def enum_value(name: str) -> int:
    """A dialect constant (enum entry or message id), e.g. ``MAV_MODE_FLAG_SAFETY_ARMED``."""
    return int(getattr(dialect(), name))


# --- encoder ---------------------------------------------------------------------------------------------

class Encoder:
    """Packs MAVLink 2 frames byte-identical to pymavlink's, optionally signed.

    ``pack(name, **fields)`` takes the fields by name (missing ones are zero); ``packer(name)`` gives
    a faster positional packer taking the fields in declaration order (pymavlink's ``*_encode``
    order), with arrays as sequences.
    """

    def __init__(self, system_id: int, component_id: int, signing_key: bytes | None = None,
                 link_id: int = 0) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.signing_key = signing_key
        self.link_id = link_id
        self.seq = 0
        self.sign_timestamp = signing_timestamp_now()
        self.frames_sent = 0
        self._header = struct.Struct("<BBBBBBBHB")

    def _frame(self, sp: MessageSpec, payload: bytes) -> bytes:
        payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 trailing-zero truncation (>= 1 byte)
        signed = self.signing_key is not None
        head = self._header.pack(MARKER_V2, len(payload), IFLAG_SIGNED if signed else 0, 0, self.seq,
                                 self.system_id, self.component_id, sp.msgid & 0xFFFF, sp.msgid >> 16)
        body = head[1:] + payload
        crc = crc_x25(body + sp.crc_extra_byte)
        frame = head[:1] + body + _CRC.pack(crc)
        self.seq = (self.seq + 1) & 0xFF
        self.frames_sent += 1
        if signed:
            self.sign_timestamp = max(self.sign_timestamp + 1, signing_timestamp_now())
            frame += struct.pack("<BQ", self.link_id, self.sign_timestamp)[:7]
            frame += hashlib.sha256(self.signing_key + frame).digest()[:6]
        return frame

    def packer(self, name: str):  # noqa: ANN201 - a callable(*fields) -> bytes
        sp = spec(name)
        order = [sp.fields.index(f) for f in sp.wire_fields]
        arrays = sp.wire_is_array
        pack = sp.packer.pack
        frame = self._frame
        if order == list(range(len(order))) and not any(arrays):
            def pack_fields(*values: Any) -> bytes:
                return frame(sp, pack(*values))
        elif not any(arrays):
            def pack_fields(*values: Any) -> bytes:
                return frame(sp, pack(*[values[i] for i in order]))
        else:
            lengths = sp.wire_lengths

            def pack_fields(*values: Any) -> bytes:
                flat: list[Any] = []
                for i, arr, n in zip(order, arrays, lengths):
                    v = values[i]
                    if arr:
                        v = list(v)
                        flat.extend(v + [0] * (n - len(v)) if len(v) < n else v[:n])
                    else:
                        flat.append(v)
                return frame(sp, pack(*flat))
        return pack_fields

    def pack(self, name: str, **fields: Any) -> bytes:
        sp = spec(name)
        unknown = set(fields) - set(sp.fields)
        if unknown:
            raise KeyError(f"{name} has no fields {sorted(unknown)}")
        values = []
        for f, arr, n, is_b in zip(sp.wire_fields, sp.wire_is_array, sp.wire_lengths, sp.wire_is_bytes):
            v = fields.get(f)
            if is_b:
                values.append(b"" if v is None else (v.encode() if isinstance(v, str) else bytes(v)))
            elif arr:
                v = [] if v is None else list(v)
                values.extend(v + [0] * (n - len(v)))
            else:
                values.append(0 if v is None else v)
        return self._frame(sp, sp.packer.pack(*values))


# --- parser ------------------------------------------------------------------------------------------------

@dataclass
class ParserStats:
    """What the parser accepted and what it dropped (and why)."""

    frames: int = 0
    bytes_in: int = 0
    garbage_bytes: int = 0  # skipped while looking for a frame start
    crc_errors: int = 0
    unknown_ids: int = 0
    unsigned_rejected: int = 0
    bad_signatures: int = 0
    replayed: int = 0  # signed, but with an old timestamp
    by_type: dict[str, int] = field(default_factory=dict)

    def dropped(self) -> int:
        return self.crc_errors + self.unknown_ids + self.unsigned_rejected + self.bad_signatures + self.replayed

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


@dataclass
class Frame:
    """One checked frame; ``fields`` decoded by :meth:`FrameParser.decode`."""

    msgid: int
    name: str
    system_id: int
    component_id: int
    seq: int
    payload: bytes
    signed: bool
    raw: bytes


def _crc_ok(buf: bytearray, i: int, plen: int, sp: MessageSpec) -> bool:
    """Whether the complete frame at ``buf[i]`` with a ``plen``-byte payload carries its CRC."""
    end = i + HEADER_LEN + plen
    return crc_x25(bytes(buf[i + 1:end]) + sp.crc_extra_byte) == buf[end] | (buf[end + 1] << 8)


class PeerFilter:
    """Keep only frames from the link's peer: the system id of the first valid frame. Frames from any
    other system id afterwards (a spoofer on the stream) are dropped and counted in :attr:`foreign`."""

    def __init__(self) -> None:
        self.system_id: int | None = None
        self.foreign = 0

    def keep(self, frames: list[Frame]) -> list[Frame]:
        if frames and self.system_id is None:
            self.system_id = frames[0].system_id
        out = [f for f in frames if f.system_id == self.system_id]
        self.foreign += len(frames) - len(out)
        return out


class FrameParser:
    """Splits a byte stream into checked MAVLink 2 frames (MAVLink 1 frames count as garbage)."""

    def __init__(self, signing_key: bytes | None = None) -> None:
        self.signing_key = signing_key
        self.stats = ParserStats()
        self._buf = bytearray()
        self._streams: dict[tuple[int, int, int], int] = {}
        self._by_id = _specs()[1]

    def feed(self, data: bytes) -> list[Frame]:
        """Add bytes; return every complete frame now available."""
        buf = self._buf
        buf += data
        st = self.stats
        st.bytes_in += len(data)
        out: list[Frame] = []
        i = 0
        n = len(buf)
        while True:
            j = buf.find(MARKER_V2, i)
            if j < 0:
                st.garbage_bytes += n - i
                i = n
                break
            if j > i:
                st.garbage_bytes += j - i
                i = j
            if n - i < HEADER_LEN:
                break
            plen, iflags = buf[i + 1], buf[i + 2]
            if iflags & ~IFLAG_SIGNED:
                st.garbage_bytes += 1
                i += 1
                continue
            total = HEADER_LEN + plen + 2 + (SIGNATURE_LEN if iflags & IFLAG_SIGNED else 0)
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            sp = self._by_id.get(msgid)
            if n - i < total:
                # Waiting for the rest of a frame that cannot be one stalls the link (a fake header claiming
                # 255 bytes held lockstep for 0.25-0.5 s): skip it now if no message has that id or that
                # length, or if a complete, checked frame already follows it.
                if sp is None or plen > sp.packer.size or self._checked_frame_after(buf, i + 1, n):
                    st.garbage_bytes += 1
                    i += 1
                    continue
                break
            if sp is None:
                st.unknown_ids += 1
                i += 1  # cannot check its CRC: treat the marker as noise and rescan
                continue
            if not _crc_ok(buf, i, plen, sp):
                st.crc_errors += 1
                i += 1
                continue
            raw = bytes(buf[i:i + total])
            signed = bool(iflags & IFLAG_SIGNED)
            sysid, compid, seq = buf[i + 5], buf[i + 6], buf[i + 4]
            i += total
            if self.signing_key is not None and not self._signature_ok(raw, signed, sysid, compid):
                continue
            st.frames += 1
            st.by_type[sp.name] = st.by_type.get(sp.name, 0) + 1
            out.append(Frame(msgid, sp.name, sysid, compid, seq, raw[HEADER_LEN:HEADER_LEN + plen], signed, raw))
        if i:
            del buf[:i]
        return out

    def _checked_frame_after(self, buf: bytearray, start: int, n: int) -> bool:
        """Whether a complete frame with a valid CRC starts somewhere in ``buf[start:n]``."""
        k = buf.find(MARKER_V2, start)
        while 0 <= k and n - k >= HEADER_LEN:
            plen, iflags = buf[k + 1], buf[k + 2]
            total = HEADER_LEN + plen + 2 + (SIGNATURE_LEN if iflags & IFLAG_SIGNED else 0)
            sp = self._by_id.get(buf[k + 7] | (buf[k + 8] << 8) | (buf[k + 9] << 16))
            if sp is not None and not iflags & ~IFLAG_SIGNED and n - k >= total and _crc_ok(buf, k, plen, sp):
                return True
            k = buf.find(MARKER_V2, k + 1)
        return False

    def _signature_ok(self, raw: bytes, signed: bool, sysid: int, compid: int) -> bool:
        st = self.stats
        if not signed:
            st.unsigned_rejected += 1
            return False
        sig_block = raw[-SIGNATURE_LEN:]
        link_id = sig_block[0]
        ts = int.from_bytes(sig_block[1:7], "little")
        if hashlib.sha256(self.signing_key + raw[:-6]).digest()[:6] != raw[-6:]:
            st.bad_signatures += 1
            return False
        key = (link_id, sysid, compid)
        last = self._streams.get(key)
        if (last is not None and ts <= last) or (last is None and ts + SIGNING_REPLAY_WINDOW < signing_timestamp_now()):
            st.replayed += 1
            return False
        self._streams[key] = ts
        return True

    @staticmethod
    def decode(frame: Frame) -> dict[str, Any]:
        """Field values by name (arrays as lists), zero-extending a truncated payload."""
        sp = _specs()[1][frame.msgid]
        payload = frame.payload
        if len(payload) < sp.packer.size:
            payload = payload + bytes(sp.packer.size - len(payload))
        vals = sp.packer.unpack(payload[:sp.packer.size])
        out: dict[str, Any] = {}
        k = 0
        for f, arr, n, is_b in zip(sp.wire_fields, sp.wire_is_array, sp.wire_lengths, sp.wire_is_bytes):
            if is_b:
                out[f] = vals[k].rstrip(b"\x00")
                k += 1
            elif arr:
                out[f] = list(vals[k:k + n])
                k += n
            else:
                out[f] = vals[k]
                k += 1
        return out

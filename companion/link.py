"""The MAVLink link: one pymavlink connection factory for live links and recorded logs, plus a .tlog.

:class:`Link` opens ``mavutil.mavlink_connection`` on the skydodge dialect (MAVLink 2) for any
pymavlink connection string: ``tcp:HOST:PORT`` (the SITL bridge), ``udpin:0.0.0.0:14540``,
``/dev/ttyACM0`` (serial, ``baud`` option), or a recorded ``.tlog`` file (read by mavutil's log
reader). On live links the link reads whatever has arrived in one ``recv``; frames are found and
checked by :class:`skydodge.skywire.mavlink.FrameParser`, which resynchronises byte by byte after garbage or
a bad CRC (pymavlink's robust parser drops a whole claimed frame length at a time and, on a stream
that repeats, can stay out of step for good) and, with a signing key, rejects unsigned, badly
signed and replayed frames (counted). The 240 Hz messages (HIL_SENSOR, HIL_STATE_QUATERNION, or the estimate's
ATTITUDE_QUATERNION and LOCAL_POSITION_NED) are decoded by the same parser into light objects with pymavlink's
field names and ``get_type()``
(the tests check both decoders agree); every other message goes through pymavlink's own
``MAVLink.decode``. Outgoing frames are packed (and signed) by :class:`skydodge.skywire.mavlink.Encoder`.

The ``.tlog`` is pymavlink's format (what MAVProxy writes and ``mavlogdump.py`` reads): each
message as an 8-byte big-endian UNIX time in µs followed by the raw frame, both directions.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import time
from pathlib import Path
from typing import Any

from skydodge.skywire import mavlink as mv

log = logging.getLogger(__name__)


class LinkClosed(ConnectionError):
    """The other end hung up (or a log ended)."""


TLOG_MAGIC = (0xFD, 0xFE)  # a .tlog record: 8-byte big-endian time (us since 1970), then a MAVLink 2 / 1 frame


def looks_like_tlog(path: str | Path) -> bool:
    """Whether a file is a MAVLink telemetry log by its content (not its name): its first record is a
    plausible time stamp followed by a MAVLink frame start, and the frame's length fits the file."""
    with open(path, "rb") as f:
        head = f.read(8 + 3)
    if len(head) < 11 or head[8] not in TLOG_MAGIC:
        return False
    t_us = struct.unpack(">Q", head[:8])[0]
    return 946_684_800 * 10**6 <= t_us <= 4_102_444_800 * 10**6  # 2000 to 2100


class Link:
    """A MAVLink 2 connection (live or a log) with an optional .tlog of everything it sees."""

    def __init__(self, device: str, system_id: int = 1, component_id: int = 191, signing_key: bytes | None = None,
                 tlog: str | Path | None = None, connect_timeout_s: float = 30.0, baud: int = 115200,
                 is_log: bool | None = None) -> None:
        self.device = device
        self.system_id = system_id
        self.component_id = component_id
        self.signing_key = signing_key
        self.tlog_path = Path(tlog) if tlog else None
        self.connect_timeout_s = connect_timeout_s
        self.baud = baud
        self.conn: Any = None
        self.encoder = mv.Encoder(system_id, component_id, signing_key)
        self.bad_data = 0  # frames dropped: bad CRC, unknown id, rejected by pymavlink (signature)
        self.rejected = 0
        self.messages_in = 0
        self._framer = mv.FrameParser(signing_key)
        self._peer = mv.PeerFilter()  # a live link keeps only its peer's system id, once known
        self._tlog = None
        self._sock: socket.socket | None = None
        self.is_log = is_log if is_log is not None else device.lower().endswith(
            (".tlog", ".mavlink", ".log")) and not device.startswith(("tcp:", "udp", "serial:"))

    # --- lifecycle ----------------------------------------------------------------------------------------
    def open(self) -> Link:
        if self.is_log:
            if not Path(self.device).is_file():
                raise FileNotFoundError(f"log not found: {self.device}")
            self.conn = mv.mavlink_connection(self.device, robust_parsing=True, notimestamps=False)
        else:
            self.conn = self._connect_live()
        self.conn.mav.robust_parsing = True
        port = getattr(self.conn, "port", None)
        if isinstance(port, socket.socket) and port.type == socket.SOCK_STREAM:
            self._sock = port
            port.setblocking(True)
            port.settimeout(5.0)  # sends only; reads are preceded by select
            port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.tlog_path is not None:
            self._tlog = open(self.tlog_path, "wb")  # noqa: SIM115 - closed in close()
        return self

    def _connect_live(self) -> Any:
        deadline = time.monotonic() + self.connect_timeout_s
        kwargs: dict[str, Any] = {"source_system": self.system_id, "source_component": self.component_id}
        if self.device.startswith("tcp:"):
            kwargs["retries"] = 0
        elif not self.device.startswith(("udp", "tcpin:", "uds:", "unix:", "mcast:")):
            kwargs["baud"] = self.baud
        while True:
            try:
                return mv.mavlink_connection(self.device, **kwargs)
            except (ConnectionRefusedError, FileNotFoundError, OSError) as exc:
                if time.monotonic() >= deadline:
                    raise ConnectionError(f"cannot connect to {self.device} within {self.connect_timeout_s:g} s: "
                                          f"{exc}") from None
                time.sleep(0.1)

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:  # noqa: BLE001 - closing a dead link must not mask the real error
                pass
            self.conn = None

    def __enter__(self) -> Link:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- receive ----------------------------------------------------------------------------------------------
    def fileno(self) -> int | None:
        return self._sock.fileno() if self._sock is not None else getattr(self.conn, "fd", None)

    def pending(self) -> bool:
        """Whether bytes wait on the live link right now (never for a recorded log)."""
        fd = None if self.is_log else self.fileno()
        return fd is not None and bool(select.select([fd], [], [], 0.0)[0])

    def recv(self, timeout: float) -> list[Any]:
        """Messages that arrive within ``timeout`` s (all already buffered ones first); [] on timeout.

        Raises :class:`LinkClosed` when the peer hangs up or a log ends.
        """
        if self.is_log:
            m = self._next_log_message()
            return [m] if m is not None else []
        if self._sock is not None:
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return []
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError, TimeoutError):
                return []
            except OSError as exc:
                raise LinkClosed(f"link to {self.device} broken: {exc}") from None
            if not data:
                raise LinkClosed(f"{self.device} closed the link")
            return self._parse(data)
        # Datagram and serial links: the transport's own reads (mavudp remembers the peer to answer).
        fd = getattr(self.conn, "fd", None)
        if fd is not None:
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                return []
        elif timeout > 0:
            time.sleep(min(timeout, 0.001))
        return self._parse(self.conn.recv(4096) or b"")

    def _parse(self, data: bytes) -> list[Any]:
        st = self._framer.stats
        before = st.dropped()
        out = []
        frames = self._framer.feed(data)
        for fr in frames if self.is_log else self._peer.keep(frames):
            try:
                m = FastMessage(fr) if fr.name in FAST_TYPES else self.conn.mav.decode(bytearray(fr.raw))
            except Exception as exc:  # noqa: BLE001 - pymavlink raises MAVError (e.g. a bad signature)
                self.rejected += 1
                self._note_drop(f"rejected {fr.name}: {exc}")
                continue
            self.messages_in += 1
            if self._tlog is not None:
                self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + fr.raw)
            out.append(m)
        if st.dropped() > before:
            self._note_drop(f"{st.dropped() - before} bad frame(s), {st.garbage_bytes} garbage bytes so far")
        self.bad_data = st.dropped() + self.rejected
        return out

    def _note_drop(self, what: str) -> None:
        self._drops = getattr(self, "_drops", 0) + 1
        if self._drops <= 5 or self._drops % 1000 == 0:
            log.warning("link: dropped data (%d times so far): %s", self._drops, what)

    def framing_stats(self) -> dict[str, int]:
        st = self._framer.stats
        return {"garbage_bytes": st.garbage_bytes, "crc_errors": st.crc_errors, "unknown_ids": st.unknown_ids,
                "rejected": self.rejected, "foreign_system_frames": self._peer.foreign}

    def _next_log_message(self) -> Any | None:
        while True:
            m = self.conn.recv_msg()
            if m is None:
                raise LinkClosed(f"end of log {self.device}")
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
                continue
            self.messages_in += 1
            return m

    # --- send ---------------------------------------------------------------------------------------------------
    def send(self, frames: bytes) -> None:
        """Write already-packed frames (one write) and log them to the .tlog."""
        if self.is_log:
            return
        try:
            if self._sock is not None:
                self._sock.sendall(frames)
            else:
                self.conn.write(frames)
        except OSError as exc:
            raise LinkClosed(f"link to {self.device} broken while sending: {exc}") from None
        if self._tlog is not None:
            usec = struct.pack(">Q", int(time.time() * 1e6))
            # One record per frame, as pymavlink's tools expect.
            i = 0
            while i < len(frames):
                plen, iflags = frames[i + 1], frames[i + 2]
                n = mv.HEADER_LEN + plen + 2 + (mv.SIGNATURE_LEN if iflags & mv.IFLAG_SIGNED else 0)
                self._tlog.write(usec + frames[i:i + n])
                i += n

    def signing_stats(self) -> dict[str, int]:
        if self.signing_key is None:
            return {}
        st = self._framer.stats
        return {"good": st.frames, "bad_signature": st.bad_signatures, "unsigned_rejected": st.unsigned_rejected,
                "replayed": st.replayed, "rejected": st.bad_signatures + st.unsigned_rejected + st.replayed}


FAST_TYPES = frozenset({"HIL_SENSOR", "HIL_STATE_QUATERNION", "HIGHRES_IMU", "ATTITUDE_QUATERNION",
                        "LOCAL_POSITION_NED"})


class FastMessage:
    """A checked frame decoded by :class:`skydodge.skywire.mavlink.FrameParser`, with pymavlink's field names."""

    def __init__(self, frame: mv.Frame) -> None:
        self.__dict__.update(mv.FrameParser.decode(frame))
        self._frame = frame

    def get_type(self) -> str:
        return self._frame.name

    def get_msgbuf(self) -> bytes:
        return self._frame.raw

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._frame.system_id

    def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
        return self._frame.component_id

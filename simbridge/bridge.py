"""The lockstep SITL bridge: the PyBullet world behind PX4's simulator protocol over MAVLink 2.

Like PX4's simulators, the bridge listens on TCP (``127.0.0.1:4560`` by default) and the companion
connects. Per physics step (240 Hz) the bridge writes, in one ``send``:

=========================  ======================================================================
message                    content
=========================  ======================================================================
SKYDODGE_EPISODE           (SITL-only) before an episode's first sample: layout seed, indices, rates
SKYDODGE_EVENT             (SITL-only) what the last control step did: gate passed, crash, projectile
                           fired / avoided, episode end, run end
SKYDODGE_PRIVILEGED        (SITL-only) at control ticks: the teacher's 20-d privileged vector
HIL_STATE_QUATERNION       ground truth: attitude NED<-FRD (w, x, y, z), body rates FRD, lat/lon/alt
                           from a flat-earth origin, NED velocity in **integer cm/s**, specific force
                           FRD in mG. Not sent with a state estimate (``realism.estimator``, the ``real``
                           profile): the companion then has only the flight controller's estimate
ATTITUDE_QUATERNION        with a state estimate, instead: as PX4 sends its EKF's, ``time_boot_ms`` (this
LOCAL_POSITION_NED         sample's time, ms, truncated), q NED<-FRD (w, x, y, z) and the HIL_SENSOR gyro
                           as rollspeed/pitchspeed/yawspeed; NED position and velocity (float m/s). Their
                           values are the estimate: the state of ``delay_s`` ago with its errors
HIL_SENSOR                 the IMU sample: ``time_usec`` = sim time, specific force FRD m/s², gyro
                           FRD rad/s, mag FRD gauss, baro (ISA) hPa, pressure altitude m (the ISA
                           altitude of that pressure), temperature °C, ``fields_updated`` = every field
                           but diff_pressure (0x1BFF); with ``realism.imu`` / ``baro`` / ``mag`` the
                           sensors' errors. It closes the sample: a companion acts when it arrives.
HEARTBEAT                  1 Hz of wall time, both ways
=========================  ======================================================================

and the companion answers every HIL_SENSOR with HIL_ACTUATOR_CONTROLS: ``time_usec`` of the
sample it answers, ``controls[0..3]`` = rotor commands ``u ∈ [0, 1]`` (``rpm = u · max_rpm``) in
PX4 quad-X order (0 front-right CCW, 1 rear-left CCW, 2 front-left CW, 3 rear-right CW),
``mode & MAV_MODE_FLAG_SAFETY_ARMED`` arms (disarmed: every rotor stopped), ``flags`` bit
``HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP`` (1) in lockstep.

Timing. Sample ``i`` of the run has ``time_usec = round(i · 1e6 / physics_hz)``; a receiver
recovers ``i`` as ``round(time_usec · physics_hz / 1e6)`` and the sample is a control tick when
``i`` is a multiple of ``physics_hz / ctrl_hz`` (episodes always start on one). In lockstep the
physics steps only when the actuator message for the latest sample has arrived (a sample left
unanswered for ``resend_after_s`` is sent again, in case a corrupted frame cost the companion
it; the companion answers a repeated sample without running its policy again); ``realtime`` paces
to the wall clock and holds the latest command instead. Either way a companion that stays silent
for ``companion_timeout_s`` (or closes the link) is reported: the run stops with an error.

Task. The bridge flies the evaluation protocol (:func:`skydodge.simbridge.protocol.fly_protocol`: layout seeds
``seed_base + i``, ``seconds`` of sim time per layout, episodes back to back on the same course with
the layout's own generator, the running episode flown to its end) on
:class:`~skydodge.simbridge.world.PyBulletWorld`: ``step_physics`` per physics step with the held command,
``update_task`` every ``substeps`` steps with the action the held command implies, so the task
logic is exactly the in-process one.

Camera (``camera=True``): at each control tick the forward camera frame is written on its own
channel (default ``127.0.0.1:5600``, :mod:`skydodge.skywire.camera_stream`) before that tick's sensor sample.
"""

from __future__ import annotations

import json
import logging
import math
import select
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, NonNegativeInt, field_validator
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.protocol import Course, LayoutRun, ProtocolConfig, fly_protocol, profile_fields
from skydodge.simbridge.realism import Baro, DelayLine, Estimator, Imu, Mag
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.rollout import EpisodeResult
from skydodge.simbridge.sim import CRASH_CAUSES, PRIV_SLICE
from skydodge.simbridge.video import H264Writer, overlay
from skydodge.skywire import mavlink as mv
from skydodge.skywire.camera_stream import encode_frame
from skydodge.skywire.frames import (
    GRAVITY_M_S2,
    MAG_FIELD_NED_GAUSS,
    altitude_m_from_pressure_hpa,
    pressure_hpa_from_altitude_m,
)

log = logging.getLogger(__name__)

SENSOR_FIELDS_UPDATED = 0x1FFF & ~1024  # accel, gyro, mag, abs pressure, pressure alt, temperature
EARTH_RADIUS_M = 6_378_137.0
EXIT_OK, EXIT_COMPANION_LOST, EXIT_NO_COMPANION = 0, 3, 4
LINK_LOST = "link_lost"  # an episode ended by a lost companion (--reconnect)


class BridgeConfig(BaseModel):
    """How the bridge serves: sockets, timing, the protocol of layouts, recording."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field("127.0.0.1", description="listen address (loopback by default)")
    port: int = Field(4560, ge=0, le=65535, description="MAVLink TCP port; 0 picks a free one")
    camera: bool = False
    camera_port: int = Field(5600, ge=0, le=65535, description="camera stream TCP port; 0 picks a free one")
    camera_jpeg_quality: int | None = Field(None, ge=1, le=100, description="JPEG frames instead of raw RGB8")
    realtime: bool = Field(False, description="pace to the wall clock instead of lockstep")
    connect_timeout_s: float = Field(60.0, gt=0.0, description="wait this long for the companion to connect")
    companion_timeout_s: float = Field(2.0, gt=0.0, description="companion silence (wall time) that ends the run")
    resend_after_s: float = Field(0.25, gt=0.0, description="lockstep: resend an unanswered sample after this long")
    spin_s: float = Field(0.001, ge=0.0, le=1.0, description="lockstep: poll (busy) this long for the answer before "
                          "blocking on the socket; a core kept awake for a shorter round trip. 0 blocks at once")
    heartbeat_period_s: float = Field(1.0, gt=0.0)
    cpus: tuple[NonNegativeInt, ...] | None = Field(None, min_length=1, description="pin the bridge to these CPU "
                                                    "cores (Linux); unset: the OS schedules it")
    linger_s: float = Field(2.0, ge=0.0, description="after the run, wait this long for the companion to hang up")
    layouts: int = Field(1, ge=1, le=10_000)
    seconds: float = Field(30.0, gt=0.0, description="simulated time per layout")
    seed_base: int = Field(0, ge=0)
    projectiles: bool = True
    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(1, ge=0, le=255, description="MAV_COMP_ID_AUTOPILOT1: the bridge is the vehicle")
    signing_key: str | None = Field(None, description="MAVLink 2 signing key: 64 hex characters or a file")
    home_lat_deg: float = Field(47.397742, ge=-89.0, le=89.0, description="geodetic origin of the ENU world")
    home_lon_deg: float = Field(8.545594, ge=-180.0, le=180.0)
    home_alt_m: float = Field(488.0, ge=-500.0, le=9000.0)
    record: str | None = Field(None, description="write onboard + chase video here (H.264 .mp4, with time, gate "
                               "and rotor commands written on it; needs the record extra)")
    record_chase_px: tuple[int, int] = (320, 240)
    gps_hz: int = Field(10, ge=0, le=240, description="HIL_GPS rate (PX4's EKF2 needs it for a position); 0: none")
    progress_file: str | None = Field(None, description="after every episode, write the sim seconds flown and the "
                                      "episodes so far here (JSON), for a progress bar in another process")
    freewheel: bool | None = Field(None, description="until the first HIL_ACTUATOR_CONTROLS, send samples paced to "
                                   "the wall clock with the rotors off instead of waiting (PX4's simulators do: PX4 "
                                   "needs samples before its first output); unset: on for a ground start")
    reconnect: bool = Field(False, description="a companion lost mid-run ends its episode as 'link_lost' and the "
                            "bridge listens again (connect_timeout_s) and flies the next episode with whoever connects")


    _key_parses = field_validator("signing_key")(mv.check_signing_key)


def _closed_at_once(conn: socket.socket, wait_s: float = 0.05) -> bool:
    """Whether a just-accepted connection is already closed by its peer (readable, and EOF on a peek)."""
    if not select.select([conn], [], [], wait_s)[0]:
        return False
    try:
        return conn.recv(1, socket.MSG_PEEK) == b""
    except OSError:
        return True


class CompanionLost(RuntimeError):
    """The companion closed the link or stayed silent past the timeout."""

    def __init__(self, message: str, closed: bool = False) -> None:
        super().__init__(message)
        self.closed = closed  # the peer hung up (rather than stayed silent)


@dataclass
class BridgeStats:
    steps: int = 0
    ticks: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    wait_s: float = 0.0  # lockstep: wall time spent waiting for the companion's answers
    frames_sent: int = 0
    bytes_sent: int = 0
    commands: int = 0
    stale_commands: int = 0
    resent_samples: int = 0
    future_commands: int = 0
    own_clock_commands: int = 0  # answers whose time_usec is no sample's (a client's own clock): taken by order
    not_lockstep_commands: int = 0
    bad_commands: int = 0  # non-finite rotor commands (flown as rotors off)
    clamped_commands: int = 0  # rotor commands outside [0, 1] (flown clamped)
    disarmed_steps: int = 0
    companion_heartbeats: int = 0
    camera_frames: int = 0
    probes: int = 0  # connections that closed before sending a MAVLink frame (port probes, health checks)
    freewheel_steps: int = 0  # physics steps sent before the first actuator command (freewheel start)
    reconnects: int = 0  # companions that connected again after a lost link (--reconnect)
    parser: dict[str, Any] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


def time_usec_of_step(step: int, physics_hz: int) -> int:
    return (step * 1_000_000 + physics_hz // 2) // physics_hz


def step_of_time_usec(time_usec: int, physics_hz: int) -> int:
    return (time_usec * physics_hz + 500_000) // 1_000_000


def sensor_sample(pos: list[float], quat_xyzw: list[float], vel: list[float], omega_flu: list[float],
                  accel_enu: list[float], home_alt_m: float) -> dict[str, Any]:
    """The IMU and state values of one physics step, in MAVLink's frames (NED / FRD), plain floats.

    Written out with Python floats (this runs 240 times per simulated second); the tests check it
    against :mod:`skydodge.skywire.frames`.
    """
    x, y, z, w = quat_xyzw
    # R = ENU<-FLU rotation matrix.
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    # Specific force in FLU: R^T (a - g), g = (0, 0, -9.81) ENU.
    ax, ay, az = accel_enu[0], accel_enu[1], accel_enu[2] + GRAVITY_M_S2
    fx = r00 * ax + r10 * ay + r20 * az
    fy = r01 * ax + r11 * ay + r21 * az
    fz = r02 * ax + r12 * ay + r22 * az
    # Earth field: NED -> ENU is (E, N, -D); then R^T into FLU.
    mn, me, md = MAG_FIELD_NED_GAUSS
    mx_e, my_e, mz_e = me, mn, -md
    bx = r00 * mx_e + r10 * my_e + r20 * mz_e
    by = r01 * mx_e + r11 * my_e + r21 * mz_e
    bz = r02 * mx_e + r12 * my_e + r22 * mz_e
    s = 0.7071067811865476
    # q_NED<-FRD = q(ENU->NED) ⊗ q_ENU<-FLU ⊗ q(FRD->FLU), in closed form (w >= 0 not enforced).
    q_ned = (s * (w + z), s * (x + y), s * (x - y), s * (w - z))  # w, x, y, z
    alt = home_alt_m + pos[2]
    return {
        "accel_frd": (fx, -fy, -fz),
        "gyro_frd": (omega_flu[0], -omega_flu[1], -omega_flu[2]),
        "mag_frd": (bx, -by, -bz),
        "q_ned_frd_wxyz": q_ned,
        "vel_ned": (vel[1], vel[0], -vel[2]),
        "alt_m": alt,
        "abs_pressure_hpa": float(pressure_hpa_from_altitude_m(alt)),
        "temperature_c": 15.0 - 6.5e-3 * alt,
    }


def baro_mag_readings(s: dict[str, Any], baro: Baro | None, mag: Mag | None,
                      rng: np.random.Generator) -> tuple[float, float, tuple[float, float, float]]:
    """What the barometer and the magnetometer read at sample ``s`` (:func:`sensor_sample`): the absolute pressure
    (hPa), its pressure altitude (m, the ISA altitude of that pressure) and the field (FRD, gauss), with the errors
    of ``baro`` and ``mag`` (None: the exact values), drawn from ``rng`` (the baro's first, then the mag's)."""
    p_hpa, alt_m, field = s["abs_pressure_hpa"], s["alt_m"], s["mag_frd"]
    if baro is not None:
        p_hpa = float(baro.measure(np.array([p_hpa * 100.0]), rng)[0]) / 100.0
        alt_m = float(altitude_m_from_pressure_hpa(p_hpa))
    if mag is not None:
        field = tuple(mag.measure(np.array([field]), rng)[0].tolist())
    return p_hpa, alt_m, field


# HIL_GPS as a u-blox receiver in the open reports it (a perfect fix: the world has no GPS error model).
GPS_FIX_3D = 3
GPS_DOP_X100 = 100  # eph / epv: HDOP / VDOP 1.0, times 100 as MAVLink carries them
GPS_SATELLITES = 12


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(round(v))))


class SitlBridge:
    """Serve the protocol of layouts to one companion. ``open()`` binds, ``run()`` flies, ``close()``."""

    def __init__(self, world: WorldConfig, cfg: BridgeConfig) -> None:
        if world.action != "rotors":  # the actuator message holds rotor commands: nothing here runs a rate loop
            raise ValueError(f"the lockstep bridge carries rotor commands (HIL_ACTUATOR_CONTROLS), not action "
                             f"{world.action}: a CTBR world is served by the flight-controller endpoint, "
                             "`skydodge sitl --fc px4`")
        self.world = world.with_projectiles(cfg.projectiles)
        self.cfg = cfg
        self.key = mv.parse_signing_key(cfg.signing_key)
        self.stats = BridgeStats()
        self.episodes: list[EpisodeResult] = []
        self.layout_of_episode: list[int] = []
        self.error: str | None = None
        self.port: int | None = None
        self.camera_port: int | None = None
        self.cpus: tuple[int, ...] | None = None  # the cores open() pinned the process to
        self._listen: socket.socket | None = None
        self._listen_cam: socket.socket | None = None
        self._sock: socket.socket | None = None
        self._cam: socket.socket | None = None
        self._sim = None
        self._video = None
        self._peer_bytes = 0  # bytes the MAVLink peer has sent (a peer that sent any is no probe)
        self._peer = mv.PeerFilter()  # only the companion's system id, once known
        self._freewheeling = False  # no actuator command from this companion yet, and freewheel wanted
        imu = self.world.realism.imu
        self._imu = Imu(imu, 1, self.world.physics_hz) if imu.active else None  # HIL_SENSOR's errors
        self._imu_rng = np.random.default_rng(0)
        real = self.world.realism  # the baro's and the magnetometer's errors (HIL_SENSOR), on a stream of their own
        self._baro = Baro(real.baro, 1) if real.baro.active else None
        self._mag = Mag(real.mag, 1) if real.mag.active else None
        self._baro_mag_rng = np.random.default_rng(0)
        est = self.world.realism.estimator  # the flight controller's estimate instead of HIL_STATE_QUATERNION
        self._est = Estimator(est, 1, self.world.physics_hz) if est.active else None
        self._est_line = DelayLine(self._est.delay_steps, 1, 10) if self._est is not None else None
        self._est_rng = np.random.default_rng(0)

    # --- sockets ---------------------------------------------------------------------------------------
    @staticmethod
    def _bind(host: str, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            s.close()
            raise OSError(f"cannot listen on {host}:{port} ({exc.strerror}); use --port 0 for a free port") from None
        s.listen(4)
        return s

    def open(self) -> SitlBridge:
        """Bind the listening sockets (the companion may connect from now on) and build the world."""
        from skydodge.simbridge.world import PyBulletWorld

        cfg = self.cfg
        if cfg.record is not None:  # before any socket: a missing encoder is a start-up error
            self._video = H264Writer(cfg.record, self.world.ctrl_hz)
        if cfg.cpus is not None:
            from skydodge.skywire.affinity import pin_cpus

            self.cpus = pin_cpus(cfg.cpus)
            log.info("SITL bridge pinned to CPU cores %s", list(self.cpus))
        self._listen = self._bind(cfg.host, cfg.port)
        self.port = self._listen.getsockname()[1]
        if cfg.camera:
            self._listen_cam = self._bind(cfg.host, cfg.camera_port)
            self.camera_port = self._listen_cam.getsockname()[1]
        self._sim = PyBulletWorld(self.world, RewardConfig.for_phase(3 if cfg.projectiles else 2))
        self._enc = mv.Encoder(cfg.system_id, cfg.component_id, self.key)
        self._parser = mv.FrameParser(self.key)
        log.info("SITL bridge listening on %s:%d%s", cfg.host, self.port,
                 f", camera on {cfg.host}:{self.camera_port}" if cfg.camera else "")
        return self

    def close(self) -> None:
        for s in (self._sock, self._cam, self._listen, self._listen_cam):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._sock = self._cam = self._listen = self._listen_cam = None
        if self._video is not None:
            self._video.close()
            self._video = None
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    def __enter__(self) -> SitlBridge:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _accept(self) -> None:
        """Accept the companion's MAVLink connection (and its camera connection when enabled, unless held).

        A connection that is closed at once is a port probe: logged, and the bridge keeps listening.
        (A MAVLink connection that closes later but before its first valid frame is a probe too:
        :meth:`run` takes it back.) The listening sockets close once the companion's first frame
        has arrived (:meth:`_read`), so that a second client is refused at once.
        """
        deadline = getattr(self, "_connect_deadline", time.monotonic() + self.cfg.connect_timeout_s)
        pending = [s for s in (self._listen, self._listen_cam if self._cam is None else None) if s is not None]
        while pending:
            left = deadline - time.monotonic()
            if left <= 0:
                what = "camera stream" if self._sock is not None else "MAVLink link"
                raise CompanionLost(f"no companion connected to the {what} within {self.cfg.connect_timeout_s:g} s")
            watched = [self._sock] if self._sock is not None and self._listen not in pending else []
            ready, _, _ = select.select(pending + watched, [], [], min(left, 0.5))
            if watched and watched[0] in ready and _closed_at_once(self._sock, 0.0):
                log.warning("the MAVLink connection closed without a frame (a port probe?): still listening")
                self.stats.probes += 1
                self._sock.close()
                self._sock = None
                pending.append(self._listen)
                continue
            for s in ready:
                if s is self._sock:
                    continue
                conn, addr = s.accept()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if _closed_at_once(conn):
                    log.warning("connection from %s:%d closed at once (a port probe?): still listening", *addr)
                    self.stats.probes += 1
                    conn.close()
                    continue
                if s is self._listen:
                    self._sock = conn
                    log.info("companion connected from %s:%d", *addr)
                else:
                    self._cam = conn
                    conn.settimeout(self.cfg.companion_timeout_s)
                    log.info("camera client connected from %s:%d", *addr)
                pending.remove(s)

    def _signing_hint(self) -> str:
        """Why a peer that does send may still look silent: its frames fail the signing checks."""
        ps = self._parser.stats
        if ps.unsigned_rejected or ps.bad_signatures:
            return (f": signature mismatch ({ps.unsigned_rejected} unsigned and {ps.bad_signatures} badly signed "
                    "frames rejected; both sides need the same --signing-key)")
        return ""

    def _peer_confirmed(self) -> None:
        """The companion has sent a valid frame: stop listening, so that a second client is refused at once."""
        for s in (self._listen, self._listen_cam):
            if s is not None:
                s.close()
        self._listen = self._listen_cam = None

    def _take_back_probe(self, exc: CompanionLost) -> bool:
        """A MAVLink peer that hung up before one valid frame, with nothing flown yet, was a port probe or a
        health check, not the companion: drop it, start the run afresh, and listen again (True)."""
        # Still listening means no valid frame yet (the first one closes the listening sockets).
        if not exc.closed or self._peer_bytes or self.stats.steps > 0 or self._listen is None:
            return False
        log.warning("a connection closed without a MAVLink frame (a port probe?): %s; still listening", exc)
        self._sock.close()
        self._sock = None
        self._peer_bytes = 0
        probes = self.stats.probes + 1
        self.stats = BridgeStats(probes=probes)
        self.episodes.clear()
        self.layout_of_episode.clear()
        self._parser = mv.FrameParser(self.key)
        self._peer = mv.PeerFilter()
        return True


    # --- messages ------------------------------------------------------------------------------------
    def _build_packers(self) -> None:
        e = self._enc
        self._pk_sensor = e.packer("HIL_SENSOR")
        self._pk_state = e.packer("HIL_STATE_QUATERNION")
        self._pk_att = e.packer("ATTITUDE_QUATERNION")
        self._pk_lpos = e.packer("LOCAL_POSITION_NED")
        self._pk_gps = e.packer("HIL_GPS")
        self._gps_period = max(1, round(self.world.physics_hz / self.cfg.gps_hz)) if self.cfg.gps_hz else 0
        self._pk_priv = e.packer("SKYDODGE_PRIVILEGED")
        self._pk_event = e.packer("SKYDODGE_EVENT")
        self._pk_episode = e.packer("SKYDODGE_EPISODE")
        self._pk_heartbeat = e.packer("HEARTBEAT")
        d = mv.dialect()
        self._armed_flag = d.MAV_MODE_FLAG_SAFETY_ARMED
        self._lockstep_flag = d.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
        self._hb_fields = (d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_GENERIC, d.MAV_MODE_FLAG_HIL_ENABLED, 0,
                           d.MAV_STATE_ACTIVE, 3)
        self._ev = {n: getattr(d, f"SKYDODGE_EVENT_{n.upper()}") for n in
                    ("gate_passed", "crash", "projectile_fired", "projectile_avoided", "episode_end", "run_end")}

    def _sample_bytes(self, t_usec: int) -> bytes:
        ph = self._sim.physics
        s = sensor_sample(ph.pos_m[0].tolist(), ph.quat_xyzw[0].tolist(), ph.vel_m_s[0].tolist(),
                          ph.omega_b_rad_s[0].tolist(), ph.accel_m_s2[0].tolist(), self.cfg.home_alt_m)
        c = self.cfg
        pos = ph.pos_m[0]
        lat = c.home_lat_deg + math.degrees(pos[1] / EARTH_RADIUS_M)
        lon = c.home_lon_deg + math.degrees(pos[0] / (EARTH_RADIUS_M * math.cos(math.radians(c.home_lat_deg))))
        vn, ve, vd = s["vel_ned"]
        ax, ay, az = s["accel_frd"]
        gx, gy, gz = s["gyro_frd"]
        speed = min(65535, int(round(100.0 * math.sqrt(vn * vn + ve * ve + vd * vd))))
        mg = 1000.0 / GRAVITY_M_S2
        pressure_hpa, pressure_alt_m, (mx, my, mz) = baro_mag_readings(s, self._baro, self._mag, self._baro_mag_rng)
        igx, igy, igz, iax, iay, iaz = gx, gy, gz, ax, ay, az  # what the IMU reads (HIL_SENSOR)
        if self._imu is not None:  # the IMU's errors are in HIL_SENSOR only (HIL_STATE_QUATERNION is the truth)
            g, a = self._imu.measure(np.array([s["gyro_frd"]]), np.array([s["accel_frd"]]), self._imu_rng)
            (igx, igy, igz), (iax, iay, iaz) = g[0].tolist(), a[0].tolist()
        # Packed in the order sent: with signing, each frame's timestamp must exceed the one before.
        if self._est is not None:  # the flight controller's estimate instead of the truth
            state = self._estimate_bytes(t_usec, (igx, igy, igz))
        else:
            state = self._pk_state(t_usec, s["q_ned_frd_wxyz"], gx, gy, gz, int(round(lat * 1e7)),
                                   int(round(lon * 1e7)), int(round(s["alt_m"] * 1000.0)), _i16(100.0 * vn),
                                   _i16(100.0 * ve), _i16(100.0 * vd), speed, speed, _i16(ax * mg), _i16(ay * mg),
                                   _i16(az * mg))
        gps = b""
        if self._gps_period and self.stats.steps % self._gps_period == 0:
            ground_cm_s = math.hypot(vn, ve) * 100.0
            cog_cdeg = int(round(math.degrees(math.atan2(ve, vn)) * 100.0)) % 36000 if ground_cm_s >= 1.0 else 65535
            gps = self._pk_gps(t_usec, GPS_FIX_3D, int(round(lat * 1e7)), int(round(lon * 1e7)),
                               int(round(s["alt_m"] * 1000.0)), GPS_DOP_X100, GPS_DOP_X100,
                               min(65535, int(round(ground_cm_s))), _i16(100.0 * vn), _i16(100.0 * ve),
                               _i16(100.0 * vd), cog_cdeg, GPS_SATELLITES, 0, 0)
        sensor = self._pk_sensor(t_usec, iax, iay, iaz, igx, igy, igz, mx, my, mz, pressure_hpa, 0.0, pressure_alt_m,
                                 s["temperature_c"], SENSOR_FIELDS_UPDATED, 0)
        return state + gps + sensor

    def _estimate_bytes(self, t_usec: int, gyro_frd: tuple[float, float, float]) -> bytes:
        """ATTITUDE_QUATERNION and LOCAL_POSITION_NED of the estimate at this sample (the state delay_steps ago)."""
        ph = self._sim.physics
        old = self._est_line.push(np.concatenate([ph.pos_m, ph.vel_m_s, ph.quat_xyzw], axis=1))
        vel, quat = self._est.corrupt(old[:, 3:6], old[:, 6:10], self._est_rng)
        (e, n, u), (ve, vn, vu) = old[0, :3].tolist(), vel[0].tolist()
        x, y, z, w = quat[0].tolist()
        s = 0.7071067811865476  # q_NED<-FRD of q_ENU<-FLU, as sensor_sample
        t_ms = t_usec // 1000
        return (self._pk_att(t_ms, s * (w + z), s * (x + y), s * (x - y), s * (w - z), *gyro_frd, [0.0] * 4)
                + self._pk_lpos(t_ms, n, e, -u, vn, ve, -vu))

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except OSError as exc:
            raise CompanionLost(f"companion link broken while sending ({exc})") from None
        self.stats.bytes_sent += len(data)
        self.stats.frames_sent = self._enc.frames_sent

    def _heartbeat_due(self, now: float) -> bytes:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.cfg.heartbeat_period_s
            return self._pk_heartbeat(*self._hb_fields)
        return b""

    def _read(self, timeout: float) -> list[mv.Frame]:
        """Frames that arrive within ``timeout`` (wall); raises when the companion has hung up."""
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
        if not ready:
            return []
        try:
            data = self._sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            raise CompanionLost(f"companion link broken ({exc})", closed=True) from None
        if not data:
            raise CompanionLost("companion closed the link", closed=True)
        self._peer_bytes += len(data)
        frames = self._peer.keep(self._parser.feed(data))
        if frames and self._listen is not None:  # the companion's first frame
            self._peer_confirmed()
        return frames

    def _take_commands(self, frames: list[mv.Frame], t_usec: int) -> tuple | None:
        """Latest actuator command for sample ``t_usec`` among ``frames`` (others are counted and dropped).

        As PX4's simulators do, a command answers the sample it follows: the bridge advances once per
        control message. ``time_usec`` is checked only when it carries a sample's time (as skydodge's
        companion stamps it): an earlier sample's is a late answer to a resent sample (stale), a later
        sample's cannot be (future). A client that stamps its own clock is answered by order
        (``own_clock_commands``).
        """
        got = None
        decode = mv.FrameParser.decode
        hz = self.world.physics_hz
        for fr in frames:
            if fr.name == "HIL_ACTUATOR_CONTROLS":
                m = decode(fr)
                st = self.stats
                st.commands += 1
                ts = m["time_usec"]
                if time_usec_of_step(step_of_time_usec(ts, hz), hz) != ts:  # not a sample's time: its own clock
                    st.own_clock_commands += 1
                elif ts > t_usec:
                    st.future_commands += 1
                    continue
                elif not (self.cfg.realtime or self._freewheeling) and ts < t_usec:
                    st.stale_commands += 1
                    continue
                if not self.cfg.realtime and not (m["flags"] & self._lockstep_flag):
                    st.not_lockstep_commands += 1
                u = m["controls"][:4]
                if not all(math.isfinite(x) for x in u):  # never feed NaN/inf to the physics: rotors off
                    st.bad_commands += 1
                    if st.bad_commands <= 5:
                        log.warning("non-finite rotor commands %s for sample %d: rotors off", u, m["time_usec"])
                    got = ([0.0] * 4, False)
                    continue
                if not all(0.0 <= x <= 1.0 for x in u):  # flown clamped to [0, 1] (command_to_rpm), counted
                    st.clamped_commands += 1
                    if st.clamped_commands <= 5:
                        log.warning("rotor commands %s for sample %d outside [0, 1]: clamped", u, ts)
                got = (u, bool(m["mode"] & self._armed_flag))
            elif fr.name == "HEARTBEAT":
                self.stats.companion_heartbeats += 1
        return got

    # --- the run -------------------------------------------------------------------------------------------
    def run(self) -> int:
        """Accept the companion and fly every layout; returns the process exit code."""
        if self._sim is None:
            self.open()
        self._build_packers()
        self._connect_deadline = time.monotonic() + self.cfg.connect_timeout_s
        while True:
            try:
                self._accept()
            except CompanionLost as exc:
                self.error = str(exc)
                log.error("%s", exc)
                return EXIT_NO_COMPANION
            self._link_up()
            t0 = time.perf_counter()
            code = EXIT_OK
            try:
                self._fly_layouts()
                self._send(self._pk_event(time_usec_of_step(self.stats.steps, self.world.physics_hz), 0.0, 0,
                                          self._ev["run_end"], 0, 0))
            except CompanionLost as exc:
                if self._take_back_probe(exc):
                    continue
                self.error = f"{exc} (at sim step {self.stats.steps})"
                log.error("companion lost: %s", self.error)
                code = EXIT_COMPANION_LOST
            finally:
                self.stats.wall_s = time.perf_counter() - t0
                self.stats.parser = self._parser.stats.as_dict() | {"foreign_system_frames": self._peer.foreign}
            break
        if code == EXIT_OK:
            self._linger()
        return code

    def _link_up(self) -> None:
        """A companion has connected: heartbeats from now, freewheel (when wanted) until its first command."""
        cfg = self.cfg
        self._next_heartbeat = 0.0
        self._last_rx = time.monotonic()  # realtime mode: last command's arrival
        freewheel = self.world.start == "ground" if cfg.freewheel is None else cfg.freewheel
        self._freewheeling = freewheel and not cfg.realtime  # realtime never waits anyway
        self._first_command_deadline = time.monotonic() + cfg.connect_timeout_s
        self._fw_wall0, self._fw_step0 = time.perf_counter(), self.stats.steps

    def _can_reconnect(self) -> bool:
        """--reconnect, and the lost peer was the companion (it sent a frame) or came after a reconnect."""
        return self.cfg.reconnect and (self._listen is None or self.stats.reconnects > 0)

    def _reconnect(self) -> None:
        """--reconnect: drop the lost companion, listen again on the same ports, wait for the next one.
        Lockstep is paused meanwhile (no physics steps); raises :class:`CompanionLost` if none comes."""
        cfg = self.cfg
        for s in (self._sock, self._cam):
            if s is not None:
                s.close()
        self._sock = self._cam = None
        if self._listen is None:
            self._listen = self._bind(cfg.host, self.port)
            if cfg.camera:
                self._listen_cam = self._bind(cfg.host, self.camera_port)
        stats = self._parser.stats
        self._parser = mv.FrameParser(self.key)  # no half frame of the old link; its counts carry on
        self._parser.stats = stats
        self._peer = mv.PeerFilter()
        self._peer_bytes = 0
        self._connect_deadline = time.monotonic() + cfg.connect_timeout_s
        log.warning("listening again on %s:%d for up to %g s (--reconnect)", cfg.host, self.port, cfg.connect_timeout_s)
        self._accept()
        self.stats.reconnects += 1
        log.info("a companion connected again: the next episode starts")
        self._link_up()

    def _linger(self) -> None:
        """Give the companion a moment to read RUN_END and hang up first."""
        deadline = time.monotonic() + self.cfg.linger_s
        try:
            while time.monotonic() < deadline:
                self._read(max(0.0, min(0.1, deadline - time.monotonic())))
        except CompanionLost:
            pass

    @property
    def protocol(self) -> ProtocolConfig:
        cfg = self.cfg
        return ProtocolConfig(layouts=cfg.layouts, seconds=cfg.seconds, seed_base=cfg.seed_base,
                              projectiles=cfg.projectiles)

    def _fly_layouts(self) -> None:
        sim = self._sim

        def fly_episode(rng: np.random.Generator, course: Course, run: LayoutRun) -> EpisodeResult:
            ep = len(run.episodes)
            sim.reset(rng, courses=(course[0][None], course[1][None]))
            self._reset_sensors(run.seed, ep)
            res = self._fly_episode(rng, run.seed, run.index, ep)
            self.episodes.append(res)
            self.layout_of_episode.append(run.index)
            if res.crash_cause == LINK_LOST:
                self._reconnect()
            if self.cfg.progress_file is not None:
                self._write_progress(run, sum(r.duration_s for r in run.episodes))
            log.info("layout %d (seed %d) episode %d: %d gates, %s, %.2f s", run.index, run.seed, ep,
                     res.gates_passed, "success" if res.success else res.crash_cause, res.duration_s)
            return res

        fly_protocol(self.protocol, self.world, fly_episode)

    def _reset_sensors(self, seed: int, episode: int) -> None:
        """At an episode's start (the world reset): the IMU's, the estimate's and the baro's and magnetometer's
        errors drawn anew, each from a stream of its own per episode (the task's draws stay those of eval; the
        IMU's, those without an estimate or a baro)."""
        if self._imu is not None:
            self._imu_rng = np.random.default_rng([seed, episode])
            self._imu.reset(np.arange(1), self._imu_rng)
        if self._baro is not None or self._mag is not None:
            self._baro_mag_rng = np.random.default_rng([seed, episode, 2])
            for sensor in (self._baro, self._mag):
                if sensor is not None:
                    sensor.reset(np.arange(1), self._baro_mag_rng)
        if self._est is not None:  # the delay line holds the start state: as if the drone had been there all along
            self._est_rng = np.random.default_rng([seed, episode, 1])
            self._est.reset(np.arange(1), self._est_rng)
            ph = self._sim.physics
            self._est_line.reset(np.arange(1), np.concatenate([ph.pos_m, ph.vel_m_s, ph.quat_xyzw], axis=1))

    def _fly_episode(self, rng: np.random.Generator, seed: int, layout: int, episode: int) -> EpisodeResult:
        cfg, world, sim, st = self.cfg, self.world, self._sim, self.stats
        af = world.airframe
        hz, substeps = world.physics_hz, world.substeps
        dt = world.physics_dt_s
        t_usec = time_usec_of_step(st.steps, hz)
        pending = self._pk_episode(t_usec, seed, layout, episode, hz, world.ctrl_hz, world.course.n_gates,
                                   int(cfg.projectiles))
        obs = sim.observe()[0]
        gate_times: list[float] = []
        avoided = 0
        k = steps = in_view = 0  # control steps flown, of which the current gate was in the camera's view
        u = np.zeros(4)
        u_list: list[float] | None = None
        armed = False
        have_cmd = False
        zero_rpm = np.zeros((1, 4))
        rpm = zero_rpm
        wall0 = time.perf_counter() - st.sim_s  # realtime pacing reference
        try:
            while True:
                t_usec = time_usec_of_step(st.steps, hz)
                now = time.monotonic()
                out = pending + self._heartbeat_due(now)
                pending = b""
                sample = b""
                if k == 0:
                    st.ticks += 1
                    steps += 1
                    in_view += int(sim.current_gate_in_view()[0])
                    if self._cam is not None or self._video_wanted():
                        self._camera_tick(t_usec, u if armed and have_cmd else None)
                    priv = obs[PRIV_SLICE]
                    sample = self._pk_priv(t_usec, priv.tolist(), int(sim.gate_idx[0]))
                sample += self._sample_bytes(t_usec)
                self._send(out + sample)
                # Commands: lockstep waits for the answer to this sample; realtime takes what has arrived.
                if self._freewheeling:
                    got = self._freewheel_answer(t_usec)
                else:
                    got = self._await_answer(sample, t_usec) if not cfg.realtime else self._poll_answer(t_usec)
                if got is not None and (got[0] != u_list or armed != got[1]):  # held commands repeat: convert on change
                    u_list, armed = got
                    u = np.asarray(u_list, dtype=np.float64)
                    rpm = af.command_to_rpm(u)[None] if armed else zero_rpm
                have_cmd = have_cmd or got is not None
                if not (armed and have_cmd):
                    rpm = zero_rpm
                    st.disarmed_steps += 1
                sim.step_physics(rpm, 1)
                st.steps += 1
                st.sim_s += dt
                k += 1
                if cfg.realtime:
                    lag = wall0 + st.sim_s - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
                if k < substeps:
                    continue
                k = 0
                # The action the held command implies (rotors off when disarmed map to the lowest action).
                action = af.command_to_action(u if armed else np.zeros(4))
                o, _, term, trunc, ev = sim.update_task(action[None], rng)
                obs = o[0]
                if ev.gate_passed[0]:
                    gate_times.append(float(sim.t_s[0]))
                avoided += int(ev.avoided[0])
                cause = int(ev.crash_cause[0])
                gp = int(sim.gates_passed[0])
                pending = self._task_events(ev, bool(term[0] or trunc[0]), episode)
                if term[0] or trunc[0]:
                    self._send(pending)
                    return EpisodeResult(
                        gates_passed=gp, gate_times_s=gate_times, crash_cause=CRASH_CAUSES[cause],
                        success=bool(ev.success[0]), duration_s=float(sim.t_s[0]),
                        projectiles_fired=int(sim.fired_total[0]), projectiles_avoided=avoided, steps=steps,
                        gate_in_view_steps=in_view)
        except CompanionLost as exc:
            if not self._can_reconnect():
                raise
            log.warning("layout %d episode %d ends: link lost (%s)", layout, episode, exc)
            return EpisodeResult(
                gates_passed=int(sim.gates_passed[0]), gate_times_s=gate_times, crash_cause=LINK_LOST, success=False,
                duration_s=float(sim.t_s[0]), projectiles_fired=int(sim.fired_total[0]),
                projectiles_avoided=avoided, steps=steps, gate_in_view_steps=in_view)

    def _await_answer(self, sample: bytes, t_usec: int) -> tuple:
        """Lockstep: wait for the companion's answer to ``sample`` (sent again if unanswered for
        ``resend_after_s``); raises :class:`CompanionLost` after ``companion_timeout_s`` of silence."""
        cfg, st = self.cfg, self.stats
        w0 = time.perf_counter()
        deadline = time.monotonic() + cfg.companion_timeout_s
        resend = time.monotonic() + cfg.resend_after_s
        got = None
        while got is None:
            now = time.monotonic()
            left = deadline - now
            if left <= 0:
                raise CompanionLost(f"no HIL_ACTUATOR_CONTROLS for sample {t_usec} us within "
                                    f"{cfg.companion_timeout_s:g} s{self._signing_hint()}")
            if now >= resend:  # a corrupted frame on the way may have cost the companion this sample
                resend = now + cfg.resend_after_s
                st.resent_samples += 1
                self._send(sample)
            frames = mv.poll_then_wait(self._read, min(left, resend - now), cfg.spin_s)
            if frames:
                got = self._take_commands(frames, t_usec)
        st.wait_s += time.perf_counter() - w0
        return got

    def _freewheel_answer(self, t_usec: int) -> tuple | None:
        """Freewheel start: the companion's first command if it has come, else (None) this sample paced to
        the wall clock; raises :class:`CompanionLost` if none comes within ``connect_timeout_s``."""
        st, cfg = self.stats, self.cfg
        if time.monotonic() > self._first_command_deadline:
            raise CompanionLost(f"no HIL_ACTUATOR_CONTROLS within {cfg.connect_timeout_s:g} s of connecting "
                                f"(freewheel start){self._signing_hint()}")
        due = self._fw_wall0 + (st.steps + 1 - self._fw_step0) * self.world.physics_dt_s
        while True:
            got = self._take_commands(self._read(max(0.0, due - time.perf_counter())), t_usec)
            if got is not None:
                self._freewheeling = False
                log.info("first actuator command after %d freewheel steps: lockstep from sample %d us",
                         st.freewheel_steps, t_usec)
                return got
            if time.perf_counter() >= due:
                st.freewheel_steps += 1
                return None

    def _poll_answer(self, t_usec: int) -> tuple | None:
        """Realtime: the latest command that has arrived, if any; raises after ``companion_timeout_s`` without one."""
        got = self._take_commands(self._read(0.0), t_usec)
        if got is not None:
            self._last_rx = time.monotonic()
        elif time.monotonic() - self._last_rx > self.cfg.companion_timeout_s:
            raise CompanionLost(f"no HIL_ACTUATOR_CONTROLS for {self.cfg.companion_timeout_s:g} s")
        return got

    def _task_events(self, ev: Any, ended: bool, episode: int) -> bytes:
        """SKYDODGE_EVENT frames for what the last control step did (sent with the next sample)."""
        sim = self._sim
        t_s = float(sim.t_s[0])
        events = []
        if ev.gate_passed[0]:
            events.append((self._ev["gate_passed"], int(sim.gate_idx[0]) - 1, t_s))
        if ev.fired[0]:
            events.append((self._ev["projectile_fired"], 0, float(sim.fired_total[0])))
        if ev.avoided[0]:
            events.append((self._ev["projectile_avoided"], 0, float(ev.avoided[0])))
        cause = int(ev.crash_cause[0])
        if cause:
            events.append((self._ev["crash"], cause, t_s))
        if ended:
            events.append((self._ev["episode_end"], cause, t_s))
        t_ev, gp = time_usec_of_step(self.stats.steps, self.world.physics_hz), int(sim.gates_passed[0])
        return b"".join(self._pk_event(t_ev, v, episode, typ, det, gp) for typ, det, v in events)

    def _write_progress(self, run: LayoutRun, layout_sim_s: float) -> None:
        done_s = run.index * self.cfg.seconds + min(layout_sim_s, self.cfg.seconds)
        tmp = Path(self.cfg.progress_file + ".tmp")
        tmp.write_text(json.dumps({"protocol_s": done_s, "episodes": len(self.episodes),
                                   "gates_passed": sum(e.gates_passed for e in self.episodes)}))
        tmp.replace(self.cfg.progress_file)

    # --- camera and recording ------------------------------------------------------------------------
    def _video_wanted(self) -> bool:
        return self.cfg.record is not None

    def _camera_tick(self, t_usec: int, command: np.ndarray | None) -> None:
        sim = self._sim
        rgb = sim.camera_rgb()  # the stream needs pixels only, not labels (with realism.camera: late, blurred, noisy)
        if self._cam is not None:
            data = encode_frame(rgb, t_usec, self.stats.camera_frames, self.cfg.camera_jpeg_quality)
            try:
                self._cam.sendall(data)
            except OSError as exc:
                raise CompanionLost(f"camera stream blocked or closed ({exc})") from None
            self.stats.camera_frames += 1
        if self._video is not None:
            self._record(rgb, command)

    def _record(self, onboard: np.ndarray, command: np.ndarray | None) -> None:
        """One video frame: the onboard camera beside a chase view, time, gate and rotor commands written on it."""
        import cv2

        sim = self._sim
        w, h = self.cfg.record_chase_px
        chase = sim.render_chase(w, h)
        side = cv2.resize(onboard, (int(round(onboard.shape[1] * h / onboard.shape[0])), h),
                          interpolation=cv2.INTER_NEAREST)
        cmd = "disarmed" if command is None else "u " + " ".join(f"{c:.2f}" for c in command)
        lines = [f"t {float(sim.t_s[0]):5.2f} s", f"gate {int(sim.gate_idx[0]) + 1}/{self.world.course.n_gates}", cmd]
        self._video.write(overlay(np.concatenate([side, chase], axis=1), lines))

    # --- results ---------------------------------------------------------------------------------------------
    def result(self) -> dict[str, Any]:
        """Per-episode results and link statistics (JSON-able)."""
        st = self.stats
        return {
            "episodes": [{k: v for k, v in asdict(ep).items() if k not in ("path", "projectile_tracks")}
                         | {"layout": lay, "seed": self.cfg.seed_base + lay}
                         for ep, lay in zip(self.episodes, self.layout_of_episode)],
            "layouts": self.cfg.layouts, "seconds_per_layout": self.cfg.seconds, "seed_base": self.cfg.seed_base,
            "projectiles": self.cfg.projectiles, "n_gates": self.world.course.n_gates,
            "error": self.error, **profile_fields(self.world),
            "stats": asdict(st) | {"realtime_factor": round(st.realtime_factor, 3), "spin_s": self.cfg.spin_s,
                                   "cpus": list(self.cpus) if self.cpus else None},
        }


def serve(world: WorldConfig, cfg: BridgeConfig, results_json: str | Path | None = None,
          ready_file: str | Path | None = None,
          on_ready: Callable[[dict[str, Any]], None] | None = None) -> tuple[int, dict[str, Any]]:
    """Open the bridge, announce its ports (``ready_file``, ``on_ready``), fly, write the results.

    Returns (exit code, results).
    """
    with SitlBridge(world, cfg) as bridge:
        ports = {"host": cfg.host, "port": bridge.port, "camera_port": bridge.camera_port}
        if ready_file is not None:
            tmp = Path(str(ready_file) + ".tmp")
            tmp.write_text(json.dumps(ports))
            tmp.replace(ready_file)
        if on_ready is not None:
            on_ready(ports)
        code = bridge.run()
        res = bridge.result()
    if results_json is not None:
        Path(results_json).write_text(json.dumps(res, indent=1))
    return code, res

"""What makes the world as hard as a real one: rotor dynamics and IMU errors, and the profiles that set them.

One implementation of each effect, used by both engines:

- :class:`Rotors` turns the commanded rotor speeds into the ones that act, every physics step: a
  transport delay (whole physics steps), a first-order lag with time constant ``tau_s``
  (``ω̇ = (ω_cmd − ω) / τ``, integrated exactly over a step: ``ω += (ω_cmd − ω)(1 − e^(−dt/τ))``), and a
  per-rotor spread of the thrust and drag-torque coefficients drawn once per episode (a factor
  ``1 + U(−s, s)`` on ``ω²``, so thrust and its drag torque scale together).
- :class:`Imu` adds to a true gyro / accelerometer reading a bias drawn per flight (normal, σ), a bias
  random walk and white noise. The white noise of density ``N`` (unit/√Hz) sampled at ``f`` Hz has a
  standard deviation ``N·√f`` per sample; the walk of density ``K`` adds ``K·√dt`` per sample.
- :class:`AirframeDraw` is the actual airframe of each env for an episode (mass, inertia, arm, drag, thrust
  coefficient, each a factor on the nominal one); the physics integrates it, while the software (action map,
  rate loop) keeps the nominal airframe.
- :class:`CameraEffects` draws per episode a gain, a contrast and a mounting error (a small rotation of the
  camera, applied to its pose when rendering) and applies :func:`photometric` (gain, contrast, Gaussian noise,
  rounded back to uint8) to frames (:meth:`CameraEffects.later`: to a frame rendered later, with the same draws);
  :class:`FrameStream` is one camera's stream: each rendered frame
  blended with the one before (``blur``), delivered ``latency`` ticks late.
- :class:`Estimator` is what a flight controller's estimator hands a companion: the world velocity and
  the attitude of ``delay_s`` ago (whole physics steps, through a :class:`DelayLine`), the velocity
  with a bias per flight and white noise per sample (normal, per world axis), the attitude turned by
  a small rotation ``q ⊗ exp(β + ν)`` about the body axes, ``β`` per flight and ``ν`` per sample.
- :class:`Wind` is the air's velocity (world ENU) that the airframe's drag acts on, every physics step: a mean
  wind per episode (horizontal, speed ``U(min, max)``, direction uniform) plus gusts, a first-order Gauss-Markov
  (Ornstein-Uhlenbeck) process per axis with time constant ``τ`` and stationary σ, stepped exactly:
  ``x += (1 − e^(−dt/τ))(−x) + σ·√(1 − e^(−2dt/τ))·N(0, 1)``. Its per-step draws come from each env's own
  stream, seeded at its reset (so the task's draws do not depend on how many physics steps are run).
- :class:`Baro` and :class:`Mag` add to a true barometer / magnetometer reading a bias drawn per flight and white
  noise per sample (normal; the magnetometer per body axis).

Profiles (:data:`PROFILES`): ``ideal`` is every effect off (today's world, bit for bit: no random
number is drawn); ``real`` holds the values of ``docs/world.md``, each with its source.
"""

from __future__ import annotations

import copy
import functools
import math
from collections import deque
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from skydodge.simbridge.airframe import Airframe
from skydodge.skywire.frames import GRAVITY_M_S2, quat_from_rotvec, quat_multiply

ProfileName = Literal["ideal", "real"]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class _Effect(_Frozen):
    """One effect's values; it is on when any of them is not zero (off: no random number is drawn)."""

    @property
    def active(self) -> bool:
        return any(v != 0.0 for v in self.model_dump().values())


class RotorConfig(_Effect):
    """Between the commanded and the acting rotor speeds."""

    tau_s: float = Field(0.0, ge=0.0, le=0.5, description="first-order time constant of the rotor speed; 0: instant")
    delay_s: float = Field(0.0, ge=0.0, le=0.2, description="command delay, rounded to whole physics steps")
    coeff_spread: float = Field(0.0, ge=0.0, le=0.3, description="per-rotor thrust / drag-torque coefficient "
                                "factor 1 + U(-s, s), drawn once per episode")


class ImuConfig(_Effect):
    """Gyro and accelerometer errors (each axis alike and independent), SI units."""

    gyro_noise_density: float = Field(0.0, ge=0.0, le=0.1, description="white noise, rad/s/√Hz")
    gyro_bias_sigma: float = Field(0.0, ge=0.0, le=0.5, description="bias per flight, σ of a normal, rad/s")
    gyro_bias_walk: float = Field(0.0, ge=0.0, le=0.1, description="bias random walk, rad/s²/√Hz (rad/s/√s)")
    accel_noise_density: float = Field(0.0, ge=0.0, le=1.0, description="white noise, m/s²/√Hz")
    accel_bias_sigma: float = Field(0.0, ge=0.0, le=2.0, description="bias per flight, σ of a normal, m/s²")
    accel_bias_walk: float = Field(0.0, ge=0.0, le=1.0, description="bias random walk, m/s³/√Hz (m/s²/√s)")


class EstimatorConfig(_Effect):
    """The flight controller's state estimate of velocity and attitude (as an EKF fusing flow or VIO gives it)."""

    vel_noise_m_s: float = Field(0.0, ge=0.0, le=2.0, description="white noise per estimate sample, σ per world "
                                 "axis, m/s")
    vel_bias_sigma_m_s: float = Field(0.0, ge=0.0, le=2.0, description="bias per flight, σ of a normal per world "
                                      "axis, m/s")
    att_noise_rad: float = Field(0.0, ge=0.0, le=0.5, description="white noise per sample: a small rotation, σ "
                                 "per body axis, rad")
    att_bias_sigma_rad: float = Field(0.0, ge=0.0, le=0.5, description="bias per flight: a small rotation, σ per "
                                      "body axis, rad")
    delay_s: float = Field(0.0, ge=0.0, le=0.2, description="the estimate is of the state this long ago, rounded "
                           "to whole physics steps")


class AirframeRandomConfig(_Effect):
    """The actual airframe of an episode around the nominal one (``WorldConfig.airframe``, what the software
    believes: the action map, hover thrust and the rate loop stay on it). Each factor is ``1 + U(−p, p)/100``,
    drawn per episode and env."""

    mass_pct: float = Field(0.0, ge=0.0, le=50.0, description="mass spread, ± %")
    inertia_pct: float = Field(0.0, ge=0.0, le=50.0, description="inertia spread (all three axes together), ± %")
    arm_pct: float = Field(0.0, ge=0.0, le=30.0, description="arm length spread (the rotors' roll/pitch lever), ± %")
    drag_pct: float = Field(0.0, ge=0.0, le=100.0, description="linear drag spread, ± %")
    thrust_pct: float = Field(0.0, ge=0.0, le=30.0, description="thrust and drag-torque coefficient spread (so the "
                              "thrust-to-weight), ± %")
    mass_offset: float = Field(0.0, ge=-0.5, le=1.0, description="the actual mass is the nominal times 1 + this, "
                               "before the spread (a robustness sweep's factor)")


class CameraEffectsConfig(_Effect):
    """What a real small camera does to the frames a policy gets (uint8 RGB, values in 0..255)."""

    latency_s: float = Field(0.0, ge=0.0, le=0.5, description="the frame delivered at a control tick was rendered "
                             "this long before, rounded to whole control ticks (the camera's rate)")
    gain_pct: float = Field(0.0, ge=0.0, le=80.0, description="exposure / gain: brightness × (1 + U(−p, p)/100), "
                            "per episode")
    contrast_pct: float = Field(0.0, ge=0.0, le=80.0, description="contrast about mid-grey × (1 + U(−p, p)/100), "
                                "per episode")
    noise_sigma: float = Field(0.0, ge=0.0, le=50.0, description="sensor noise: Gaussian per pixel and channel, σ "
                               "in 0..255 units")
    blur: float = Field(0.0, ge=0.0, le=0.9, description="motion blur, cheaply: the weight of the previous rendered "
                        "frame in the delivered one ((1 − b)·now + b·before)")
    mount_pitch_sigma_deg: float = Field(0.0, ge=0.0, le=10.0, description="mounting error about the camera's x "
                                         "(tilt), σ of a normal per episode, degrees")
    mount_yaw_sigma_deg: float = Field(0.0, ge=0.0, le=10.0, description="mounting error about the camera's y "
                                       "(pan), σ of a normal per episode, degrees")

    def latency_ticks(self, ctrl_hz: int) -> int:
        return int(round(self.latency_s * ctrl_hz))


class WindConfig(_Effect):
    """The air's velocity (world ENU) that the airframe's drag acts on: a mean wind per episode and gusts."""

    speed_min_m_s: float = Field(0.0, ge=0.0, le=15.0, description="mean wind speed, drawn U(min, max) per episode; "
                                 "horizontal, its direction uniform")
    speed_max_m_s: float = Field(0.0, ge=0.0, le=15.0, description="see speed_min_m_s")
    gust_sigma_m_s: float = Field(0.0, ge=0.0, le=5.0, description="gusts on each horizontal axis: the stationary σ "
                                  "of a first-order Gauss-Markov process")
    gust_vertical_sigma_m_s: float = Field(0.0, ge=0.0, le=5.0, description="gusts on the vertical axis: its "
                                           "stationary σ")
    gust_tau_s: float = Field(0.0, ge=0.0, le=60.0, description="the gusts' time constant (autocorrelation "
                              "e^(−Δt/τ)); must be > 0 when a gust σ is")

    @model_validator(mode="after")
    def _ranges(self) -> WindConfig:
        if self.speed_min_m_s > self.speed_max_m_s:
            raise ValueError(f"speed_min_m_s ({self.speed_min_m_s}) must be <= speed_max_m_s ({self.speed_max_m_s})")
        if (self.gust_sigma_m_s or self.gust_vertical_sigma_m_s) and self.gust_tau_s <= 0.0:
            raise ValueError(f"gust_tau_s must be > 0 (in (0, 60] s) when a gust σ is set, got {self.gust_tau_s}")
        return self


class BaroConfig(_Effect):
    """Barometer errors, on the absolute pressure (the pressure altitude follows it)."""

    noise_pa: float = Field(0.0, ge=0.0, le=100.0, description="white noise per sample, σ, Pa")
    bias_sigma_pa: float = Field(0.0, ge=0.0, le=500.0, description="bias per flight, σ of a normal, Pa")


class MagConfig(_Effect):
    """Magnetometer errors (each body axis alike and independent)."""

    noise_gauss: float = Field(0.0, ge=0.0, le=0.5, description="white noise per sample, σ per axis, gauss")
    bias_sigma_gauss: float = Field(0.0, ge=0.0, le=1.0, description="bias per flight, σ of a normal per axis, gauss")


class RealismConfig(_Frozen):
    rotors: RotorConfig = RotorConfig()
    imu: ImuConfig = ImuConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    airframe: AirframeRandomConfig = AirframeRandomConfig()
    camera: CameraEffectsConfig = CameraEffectsConfig()
    wind: WindConfig = WindConfig()
    baro: BaroConfig = BaroConfig()
    mag: MagConfig = MagConfig()


DEG = math.pi / 180.0
G = 9.80665  # standard gravity, for the datasheet's mg and µg
PROFILES: dict[str, RealismConfig] = {
    "ideal": RealismConfig(),
    "real": RealismConfig(
        # Rotors: an assumed lag and delay for a brushed 7 mm motor with its ESC loop (no datasheet gives them;
        # docs/world.md says so), and ±5 % between rotors (assumed: props and motors of one batch).
        rotors=RotorConfig(tau_s=0.03, delay_s=0.01, coeff_spread=0.05),
        # IMU: Bosch BMI088 (the Crazyflie 2.1's), datasheet BST-BMI088-DS000-19: gyro noise density
        # 0.014 °/s/√Hz, zero-rate offset 1 °/s (typical); accelerometer noise density 175 µg/√Hz, zero-g
        # offset 20 mg (typical). The walks are assumed (the datasheet gives none).
        imu=ImuConfig(gyro_noise_density=0.014 * DEG, gyro_bias_sigma=1.0 * DEG, gyro_bias_walk=1e-4,
                      accel_noise_density=175e-6 * G, accel_bias_sigma=20e-3 * G, accel_bias_walk=1e-3),
        # State estimate: assumed, of the order an EKF fusing optical flow or VIO reaches on a small drone
        # (docs/world.md): velocity within ~0.1 m/s, roll/pitch within ~1°; late by the link and the stream's
        # schedule (PX4's output predictor makes up the fusion delay itself): 12.5 ms, 3 physics steps.
        estimator=EstimatorConfig(vel_noise_m_s=0.05, vel_bias_sigma_m_s=0.05, att_noise_rad=0.5 * DEG,
                                  att_bias_sigma_rad=1.0 * DEG, delay_s=0.0125),
        # Airframe: assumed spreads for a Crazyflie-class build (battery and payload, a deck, prop wear).
        airframe=AirframeRandomConfig(mass_pct=10.0, inertia_pct=15.0, arm_pct=3.0, drag_pct=30.0, thrust_pct=10.0),
        # Camera: assumed for a small CMOS module with auto-exposure over a wireless/USB link: a frame one tick
        # (42 ms at 24 Hz) late, ±20 % gain, ±10 % contrast, σ 3 of 255 noise, a light blur, ±1° mounting.
        camera=CameraEffectsConfig(latency_s=1 / 24, gain_pct=20.0, contrast_pct=10.0, noise_sigma=3.0, blur=0.2,
                                   mount_pitch_sigma_deg=1.0, mount_yaw_sigma_deg=1.0),
        # Wind: a light wind, 0-3 m/s mean (assumed), with gusts scaled from the Dryden model's low-altitude
        # relations (MIL-F-8785C / MIL-HDBK-1797): σ_w = 0.1·W20, σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4 (h in
        # ft); at W20 = 3 m/s and h ≈ 5 ft (1.5 m, below the model's nominal range) σ_w = 0.3 m/s, σ_u ≈ 0.6 m/s:
        # taken as 0.5 and 0.3 m/s. τ 2 s assumed (Dryden's longitudinal gust is this first-order process with
        # τ = L_u / V; L_u ≈ 12 m at 1.5 m over a few m/s gives 2-6 s).
        wind=WindConfig(speed_min_m_s=0.0, speed_max_m_s=3.0, gust_sigma_m_s=0.5, gust_vertical_sigma_m_s=0.3,
                        gust_tau_s=2.0),
        # Baro: Bosch BMP388 (the Crazyflie 2.1's), datasheet BST-BMP388-DS001-07: RMS noise 0.9 Pa at ×8 pressure
        # oversampling with IIR coefficient 3 (the datasheet's "drone" setting, 50 Hz); bias per flight: its
        # relative accuracy ±0.08 hPa (900-1100 hPa, 25-40 °C) taken as σ 8 Pa.
        baro=BaroConfig(noise_pa=0.9, bias_sigma_pa=8.0),
        # Mag: the Crazyflie 2.1 has none; a common flight-controller magnetometer, the Bosch BMM150 (datasheet
        # BST-BMM150-DS001): RMS noise 0.6 µT (0.006 gauss) in its "regular" preset; bias per flight σ 2 µT
        # (0.02 gauss) assumed, the residual of a hard-iron calibration.
        mag=MagConfig(noise_gauss=0.006, bias_sigma_gauss=0.02),
    ),
}


def profile_overrides(name: str, realism: RealismConfig) -> dict[str, float]:
    """The values of ``realism`` that differ from profile ``name``'s, by dotted field (``"rotors.tau_s"``): what
    ``--set realism.…`` moved (empty for the profile as it is)."""
    base = PROFILES[name].model_dump()
    return {f"{part}.{k}": v for part, values in realism.model_dump().items() for k, v in values.items()
            if base[part][k] != v}


def profile_values(name: str) -> dict:
    """The plain values of a profile (for a config's base before its own overrides)."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    return PROFILES[name].model_dump(mode="json")


class Rotors:
    """Acting rotor speeds (n, 4) from commanded ones, one physics step at a time (see the module doc)."""

    def __init__(self, cfg: RotorConfig, n: int, physics_hz: int) -> None:
        self.cfg = cfg
        self.n = n
        dt = 1.0 / physics_hz
        self.alpha = 1.0 - math.exp(-dt / cfg.tau_s) if cfg.tau_s > 0.0 else 1.0
        self.delay_steps = int(round(cfg.delay_s * physics_hz))
        self.rpm = np.zeros((n, 4))
        self.factor = np.ones((n, 4))
        self._queue = np.zeros((self.delay_steps, n, 4))  # commands on their way, oldest at _head
        self._head = 0

    def reset(self, idx: np.ndarray, rng: np.random.Generator, rpm: np.ndarray | float = 0.0) -> None:
        """Envs ``idx`` start with the rotors at ``rpm`` (already reached, none in flight) and new factors."""
        self.rpm[idx] = rpm
        self._queue[:, idx] = self.rpm[idx]
        s = self.cfg.coeff_spread
        if s > 0.0:
            self.factor[idx] = 1.0 + rng.uniform(-s, s, (np.size(idx), 4))

    def step(self, rpm_cmd: np.ndarray) -> np.ndarray:
        """One physics step: the rotor speeds whose ω² acts (the spread folded in), (n, 4)."""
        if self.delay_steps:
            arriving = self._queue[self._head].copy()
            self._queue[self._head] = rpm_cmd
            self._head = (self._head + 1) % self.delay_steps
            rpm_cmd = arriving
        self.rpm = self.rpm + self.alpha * (rpm_cmd - self.rpm)
        return self.rpm * np.sqrt(self.factor) if self.cfg.coeff_spread > 0.0 else self.rpm


class Imu:
    """A gyro and an accelerometer with errors (see the module doc); readings (n, 3) in any body frame."""

    def __init__(self, cfg: ImuConfig, n: int, rate_hz: float) -> None:
        self.cfg = cfg
        self.n = n
        self.dt = 1.0 / rate_hz
        self.gyro_bias = np.zeros((n, 3))
        self.accel_bias = np.zeros((n, 3))

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        m = np.size(idx)
        self.gyro_bias[idx] = rng.normal(0.0, self.cfg.gyro_bias_sigma, (m, 3))
        self.accel_bias[idx] = rng.normal(0.0, self.cfg.accel_bias_sigma, (m, 3))

    def measure(self, gyro: np.ndarray, accel: np.ndarray, rng: np.random.Generator,
                elapsed_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One sample: the readings with bias and white noise; the biases walk on over ``elapsed_s`` (by
        default one sample period: less often, e.g. once per control step, walks as far)."""
        c = self.cfg
        root_rate, root_dt = 1.0 / math.sqrt(self.dt), math.sqrt(self.dt if elapsed_s is None else elapsed_s)
        g = gyro + self.gyro_bias + rng.normal(0.0, c.gyro_noise_density * root_rate, (self.n, 3))
        a = accel + self.accel_bias + rng.normal(0.0, c.accel_noise_density * root_rate, (self.n, 3))
        self.gyro_bias = self.gyro_bias + rng.normal(0.0, c.gyro_bias_walk * root_dt, (self.n, 3))
        self.accel_bias = self.accel_bias + rng.normal(0.0, c.accel_bias_walk * root_dt, (self.n, 3))
        return g, a


class Baro:
    """A barometer with errors (see the module doc): absolute pressures (n,) in Pa."""

    def __init__(self, cfg: BaroConfig, n: int) -> None:
        self.cfg = cfg
        self.n = n
        self.bias_pa = np.zeros(n)

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        self.bias_pa[idx] = rng.normal(0.0, self.cfg.bias_sigma_pa, np.size(idx))

    def measure(self, pressure_pa: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One sample: the pressures with the bias and a new draw of the noise."""
        return pressure_pa + self.bias_pa + rng.normal(0.0, self.cfg.noise_pa, self.n)


class Mag:
    """A magnetometer with errors (see the module doc): readings (n, 3) in any body frame, gauss."""

    def __init__(self, cfg: MagConfig, n: int) -> None:
        self.cfg = cfg
        self.n = n
        self.bias_gauss = np.zeros((n, 3))

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        self.bias_gauss[idx] = rng.normal(0.0, self.cfg.bias_sigma_gauss, (np.size(idx), 3))

    def measure(self, field_gauss: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One sample: the field with the bias and a new draw of the noise."""
        return field_gauss + self.bias_gauss + rng.normal(0.0, self.cfg.noise_gauss, (self.n, 3))


class Wind:
    """The air's velocity (n, 3), world ENU, m/s, one physics step at a time (see the module doc)."""

    BLOCK = 64  # gust draws are taken from each env's stream this many steps at a time

    def __init__(self, cfg: WindConfig, n: int, physics_hz: int) -> None:
        self.cfg = cfg
        self.n = n
        dt = 1.0 / physics_hz
        self.sigma = np.array([cfg.gust_sigma_m_s, cfg.gust_sigma_m_s, cfg.gust_vertical_sigma_m_s])
        self.gusts = bool(self.sigma.any())
        tau = cfg.gust_tau_s if self.gusts else 1.0
        self.keep = math.exp(-dt / tau)  # x += (1 − e^(−dt/τ))(−x) + kick·z, written as x·e^(−dt/τ) + kick·z
        self.kick = self.sigma * math.sqrt(1.0 - math.exp(-2.0 * dt / tau))
        self.mean_m_s = np.zeros((n, 3))
        self.gust_m_s = np.zeros((n, 3))
        self.rngs: list[np.random.Generator | None] = [None] * n
        self._rows = np.arange(n)
        self._noise = np.zeros((n, self.BLOCK, 3)) if self.gusts else None
        self._at = np.full(n, self.BLOCK)  # each env's next draw in its block (BLOCK: a new block is due)
        self._until = 0  # steps before any env's block runs out

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        """New winds for envs ``idx``: a mean (speed, direction), a stream for the gusts, the gusts drawn from
        their stationary distribution (the air was turbulent before the episode)."""
        c, idx = self.cfg, np.atleast_1d(idx)
        m = idx.size
        speed = rng.uniform(c.speed_min_m_s, c.speed_max_m_s, m)
        heading = rng.uniform(0.0, 2.0 * math.pi, m)
        seeds = rng.integers(0, 2**63 - 1, m)
        self.mean_m_s[idx] = np.stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros(m)], axis=1)
        for i, s in zip(idx.tolist(), seeds.tolist()):
            self.rngs[i] = np.random.default_rng(s)
            self.gust_m_s[i] = self.rngs[i].normal(0.0, 1.0, 3) * self.sigma if self.gusts else 0.0
        self._at[idx] = self.BLOCK
        self._until = 0

    def step(self) -> np.ndarray:
        """One physics step: the gusts move on; the air's velocity over this step (n, 3)."""
        if self.gusts:
            at = self._at
            if self._until <= 0:
                for i in np.flatnonzero(at >= self.BLOCK).tolist():
                    self._noise[i] = self.rngs[i].standard_normal((self.BLOCK, 3))
                    at[i] = 0
                self._until = self.BLOCK - int(at.max())
            z = self._noise[self._rows, at]
            at += 1
            self._until -= 1
            self.gust_m_s = self.gust_m_s * self.keep + self.kick * z
        return self.mean_m_s + self.gust_m_s


class DelayLine:
    """Values (n, k) given back ``depth`` pushes after they went in (``depth`` 0: at once)."""

    def __init__(self, depth: int, n: int, k: int) -> None:
        self.depth = depth
        self._queue = np.zeros((depth, n, k))  # oldest at _head
        self._head = 0

    def reset(self, idx: np.ndarray, value: np.ndarray) -> None:
        """Envs ``idx`` hold ``value`` (m, k) in every slot: as if they had been there all along."""
        self._queue[:, idx] = value

    def push(self, value: np.ndarray) -> np.ndarray:
        if not self.depth:
            return value
        out = self._queue[self._head].copy()
        self._queue[self._head] = value
        self._head = (self._head + 1) % self.depth
        return out


class Estimator:
    """The errors of a flight controller's estimate of ``n`` drones (see the module doc); the delay is the
    caller's (:class:`DelayLine`, :attr:`delay_steps`), as each engine samples the state differently."""

    def __init__(self, cfg: EstimatorConfig, n: int, physics_hz: int) -> None:
        self.cfg = cfg
        self.n = n
        self.delay_steps = int(round(cfg.delay_s * physics_hz))
        self.vel_bias = np.zeros((n, 3))
        self.att_bias = np.zeros((n, 3))

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        m = np.size(idx)
        self.vel_bias[idx] = rng.normal(0.0, self.cfg.vel_bias_sigma_m_s, (m, 3))
        self.att_bias[idx] = rng.normal(0.0, self.cfg.att_bias_sigma_rad, (m, 3))

    def corrupt(self, vel_m_s: np.ndarray, quat_xyzw: np.ndarray, rng: np.random.Generator,
                idx: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """One estimate sample of envs ``idx`` from their (already delayed) true world velocity (m, 3) and
        ENU<-FLU attitude (m, 4): (velocity, attitude) with the bias and a new draw of the noise."""
        c = self.cfg
        m = len(vel_m_s)
        vel = vel_m_s + self.vel_bias[idx] + rng.normal(0.0, c.vel_noise_m_s, (m, 3))
        turn = self.att_bias[idx] + rng.normal(0.0, c.att_noise_rad, (m, 3))
        return vel, quat_multiply(quat_xyzw, quat_from_rotvec(turn))


class AirframeDraw:
    """The actual airframes (n envs) drawn per episode around a nominal one (an :class:`~skydodge.simbridge.airframe.
    Airframe`): what the physics integrates. Arrays in SI units; the wrench is the nominal one scaled."""

    def __init__(self, cfg: AirframeRandomConfig, nominal: Airframe, n: int) -> None:
        self.cfg = cfg
        self.nominal = nominal
        self.n = n
        self.mass_kg = np.full(n, nominal.mass_kg * (1.0 + cfg.mass_offset))
        self.inertia_kg_m2 = np.tile(nominal.inertia_diag_kg_m2, (n, 1))
        self.arm_scale = np.ones(n)
        self.drag_kg_s = np.full(n, nominal.drag_kg_s)
        self.thrust_scale = np.ones(n)

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        """New airframes for envs ``idx``: five uniform draws each (mass, inertia, arm, drag, thrust)."""
        c, nom = self.cfg, self.nominal
        pct = np.array([c.mass_pct, c.inertia_pct, c.arm_pct, c.drag_pct, c.thrust_pct]) / 100.0
        f = 1.0 + rng.uniform(-1.0, 1.0, (np.size(idx), 5)) * pct
        self.mass_kg[idx] = nom.mass_kg * (1.0 + c.mass_offset) * f[:, 0]
        self.inertia_kg_m2[idx] = nom.inertia_diag_kg_m2 * f[:, 1:2]
        self.arm_scale[idx] = f[:, 2]
        self.drag_kg_s[idx] = nom.drag_kg_s * f[:, 3]
        self.thrust_scale[idx] = f[:, 4]

    @property
    def weight_n(self) -> np.ndarray:
        return self.mass_kg * GRAVITY_M_S2

    def scale_wrench(self, thrust_n: np.ndarray, torque_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nominal airframe's wrench (n,), (n, 3) of some rotor speeds, made this airframe's: thrust and the
        drag torque scale with the coefficient, the roll/pitch torques with it and the arm."""
        ts = self.thrust_scale
        lever = ts * self.arm_scale
        return thrust_n * ts, torque_b * np.stack([lever, lever, ts], axis=1)


def photometric(rgb: np.ndarray, gain: np.ndarray | float, contrast: np.ndarray | float, noise_sigma: float,
                rng: np.random.Generator | None) -> np.ndarray:
    """Frames (..., H, W, 3) uint8 through a gain and a contrast (per frame: arrays of the leading shape) and
    Gaussian noise of σ ``noise_sigma``: ``gain · (128 + contrast · (x − 128)) + noise``, rounded, clipped."""
    lead = np.shape(rgb)[:-3]
    g = np.reshape(np.asarray(gain, np.float32), lead + (1, 1, 1))
    c = np.reshape(np.asarray(contrast, np.float32), lead + (1, 1, 1))
    x = g * (np.float32(128.0) + c * (rgb.astype(np.float32) - np.float32(128.0)))
    if noise_sigma > 0.0:
        x += rng.normal(0.0, noise_sigma, np.shape(rgb)).astype(np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def camera_turn(pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation (3, 3) of a camera frame (x right, y down, z forward) by a mounting error: tilt about x, then pan
    about y; ``r_wc @ camera_turn(...)`` is the actual camera's world-from-camera rotation."""
    cp, sp, cy, sy = math.cos(pitch_rad), math.sin(pitch_rad), math.cos(yaw_rad), math.sin(yaw_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return rx @ ry


class CameraEffects:
    """Per-episode camera errors of ``n`` envs (see the module doc); per-frame noise from each env's own stream,
    seeded at its reset (so the task's draws do not depend on how many frames are rendered)."""

    def __init__(self, cfg: CameraEffectsConfig, n: int) -> None:
        self.cfg = cfg
        self.gain = np.ones(n)
        self.contrast = np.ones(n)
        self.mount_rad = np.zeros((n, 2))  # pitch (tilt), yaw (pan)
        self.rngs = [np.random.default_rng(0) for _ in range(n)]

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        c, idx = self.cfg, np.atleast_1d(idx)
        m = idx.size
        u = rng.uniform(-1.0, 1.0, (m, 2)) * np.array([c.gain_pct, c.contrast_pct]) / 100.0
        mount = rng.normal(0.0, 1.0, (m, 2)) * np.radians([c.mount_pitch_sigma_deg, c.mount_yaw_sigma_deg])
        seeds = rng.integers(0, 2**63 - 1, m)
        self.gain[idx], self.contrast[idx], self.mount_rad[idx] = 1.0 + u[:, 0], 1.0 + u[:, 1], mount
        for i, s in zip(idx.tolist(), seeds.tolist()):
            self.rngs[i] = np.random.default_rng(s)

    def turn(self, i: int) -> np.ndarray | None:
        """Env ``i``'s mounting error as a camera-frame rotation (None without one)."""
        if not (self.cfg.mount_pitch_sigma_deg or self.cfg.mount_yaw_sigma_deg):
            return None
        return camera_turn(*self.mount_rad[i].tolist())

    def apply(self, rgb: np.ndarray, i: int) -> np.ndarray:
        """Env ``i``'s frame (H, W, 3) with its gain, contrast and a new draw of the noise."""
        c = self.cfg
        if not (c.gain_pct or c.contrast_pct or c.noise_sigma):
            return rgb
        return photometric(rgb, self.gain[i], self.contrast[i], c.noise_sigma, self.rngs[i])

    def later(self, i: int, shape: tuple[int, ...]) -> Callable[[np.ndarray], np.ndarray] | None:
        """Env ``i``'s :meth:`apply` for a frame of ``shape`` (H, W, 3) rendered later (the batched renderer
        renders a shard's frames together): this frame's gain, contrast and noise draw are taken now, and env
        ``i``'s noise stream moves on as :meth:`apply` moves it, so the frames after get the same draws in
        either renderer. None without photometric effects."""
        c = self.cfg
        if not (c.gain_pct or c.contrast_pct or c.noise_sigma):
            return None
        rng = copy.deepcopy(self.rngs[i])
        if c.noise_sigma > 0.0:
            self.rngs[i].normal(0.0, c.noise_sigma, shape)  # the draw apply makes, for the stream's next frame
        return functools.partial(photometric, gain=float(self.gain[i]), contrast=float(self.contrast[i]),
                                 noise_sigma=c.noise_sigma, rng=rng)


class FrameStream:
    """One camera's stream: rendered frames blended with the one before (``blur``) and delivered ``latency_ticks``
    pushes late (at an episode's start, the first frame until there is an older one)."""

    def __init__(self, latency_ticks: int, blur: float) -> None:
        self.blur = blur
        self._queue: deque[np.ndarray] = deque(maxlen=latency_ticks + 1)
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        self._queue.clear()
        self._prev = None

    def push(self, rgb: np.ndarray) -> np.ndarray:
        """The frame rendered now in; the one to deliver now out."""
        frame = rgb
        if self.blur > 0.0 and self._prev is not None:
            b = np.float32(self.blur)
            frame = np.rint((1 - b) * rgb.astype(np.float32) + b * self._prev.astype(np.float32)).astype(np.uint8)
        self._prev = rgb
        self._queue.append(frame)
        return self._queue[0]

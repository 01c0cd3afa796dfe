"""The companion's configuration: one frozen pydantic model (YAML/JSON file + ``key=value`` overrides)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, NonNegativeInt, field_validator, model_validator
from skydodge.skywire.mavlink import check_signing_key


class CompanionConfig(BaseModel):
    """Link, policy, camera, rates, timeouts and the failsafe of the onboard process.

    Defaults face the SITL bridge on loopback. Timeouts are wall-clock seconds unless a name says
    ``sim``; every one of them leads to a logged failsafe or a non-zero exit, never a silent hold.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    connect: str = Field("tcp:127.0.0.1:4560", description="pymavlink connection string (tcp:, udpin:, serial ...)")
    policy: str = "teacher"
    runtime: Literal["onnx", "onnx-int8", "torch"] = "onnx"
    zoo: str | None = Field(None, description="weights folder (default: the shipped zoo)")
    threads: int = Field(1, ge=1, le=64, description="inference threads")
    cpus: tuple[NonNegativeInt, ...] | None = Field(None, min_length=1, description="pin the process to these "
                                                    "CPU cores (Linux): a control loop on a core of its own keeps "
                                                    "its caches warm between ticks; unset: the OS schedules it")
    camera: str | None = Field(None, description="sim:tcp:HOST:PORT, an OpenCV device index, a file or a URL")
    physics_hz: int = Field(240, ge=1, le=10_000, description="IMU sample rate (the bridge's SKYDODGE_EPISODE wins)")
    ctrl_hz: int = Field(24, ge=1, le=1000, description="policy rate; must divide physics_hz")
    thrust_to_weight: float = Field(2.25, gt=1.0, description="airframe: fixes the action -> rotor command map")
    lockstep: bool = Field(True, description="set HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP")
    connect_timeout_s: float = Field(30.0, gt=0.0)
    imu_timeout_s: float = Field(0.5, gt=0.0, description="no HIL_SENSOR for this long -> failsafe")
    link_timeout_s: float = Field(10.0, gt=0.0, description="no HIL_SENSOR for this long -> give up, exit non-zero")
    state_source: Literal["auto", "truth", "estimate"] = Field("auto", description="velocity and attitude from: "
                                                               "truth, HIL_STATE_QUATERNION (SITL's ground truth); "
                                                               "estimate, the flight controller's "
                                                               "ATTITUDE_QUATERNION and LOCAL_POSITION_NED only; "
                                                               "auto, the truth until an estimate arrives, then "
                                                               "the estimate only")
    state_max_age_s: float = Field(0.05, gt=0.0, description="sim time: attitude/velocity older than the IMU sample")
    camera_timeout_s: float = Field(1.0, gt=0.0, description="no camera frame for a vision policy's tick -> failsafe")
    camera_max_age_s: float = Field(0.1, gt=0.0, description="sim time: oldest frame a vision policy may use")
    failsafe: Literal["cut", "hover"] = Field("cut", description="cut: disarm, rotors off; hover: hover command")
    failsafe_period_s: float = Field(0.02, gt=0.0, description="resend the safe command this often while starved")
    spin_s: float = Field(0.0, ge=0.0, le=1.0, description="poll the link (busy) this long before blocking on it: "
                          "a core kept awake for a lower, steadier tick latency; 0 blocks at once")
    gc_between_ticks: bool = Field(True, description="run Python's garbage collector only right after a command "
                                   "goes out, never inside a control tick (startup objects frozen out of it); "
                                   "false: CPython collects wherever its thresholds are crossed")
    warm_before_tick: bool = Field(True, description="right after answering the sample before a tick, run the "
                                   "policy once on its last inputs (output discarded), so that the tick finds "
                                   "its weights in the CPU caches; one more inference per tick")
    spin_before_tick_s: float = Field(0.02, ge=0.0, le=1.0, description="after answering the sample before a "
                                      "tick, poll the link (busy) up to this long for the tick's sample (at least "
                                      "spin_s): the core stays awake through the last few ms before the tick (2+ "
                                      "cores only); 0: spin_s alone")
    heartbeat_period_s: float = Field(1.0, gt=0.0)
    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(191, ge=0, le=255, description="MAV_COMP_ID_ONBOARD_COMPUTER")
    signing_key: str | None = Field(None, description="MAVLink 2 signing key: 64 hex characters or a file")
    tlog: str | None = Field(None, description="write a .tlog of the link here")
    stats_json: str | None = Field(None, description="write tick timings and link statistics here at exit")
    exit_on_run_end: bool = Field(True, description="exit when the SITL bridge reports the end of its run")

    _key_parses = field_validator("signing_key")(check_signing_key)

    @model_validator(mode="after")
    def _rates(self) -> CompanionConfig:
        if self.physics_hz % self.ctrl_hz:
            raise ValueError(f"ctrl_hz ({self.ctrl_hz}) must divide physics_hz ({self.physics_hz})")
        return self

    @property
    def hover_command(self) -> float:
        """Rotor command ``u = rpm / max_rpm`` that hovers: ``1 / sqrt(thrust_to_weight)``."""
        return 1.0 / math.sqrt(self.thrust_to_weight)

"""The task, batched: courses, projectiles, crash/gate logic, observations and rewards.

:class:`GateDodgeSim` holds ``n`` environments on top of a physics backend
(:class:`~skydodge.simbridge.dynamics.NumpyPhysics` for training, the PyBullet world for reference runs and
SITL). Everything but the integration of the rigid body is shared, so both engines run the same
airframe, course, projectile and reward code.

Observation (float32, SI units, 33 values; networks apply their own fixed input scaling):

======  =====================================================================================
slice   content
======  =====================================================================================
0:3     v, world ENU velocity, m/s
3:6     ω, body FLU rate, rad/s
6:9     roll, pitch, yaw, rad
9:13    a_{t-1}, previous action
13:16   current gate (phase 1: the hover target) centre in body FLU, m
16:19   its orientation relative to the body, roll/pitch/yaw, rad
19:26   projectile slot 0: body-frame position (3, m), distance (1, m), velocity relative to the
        drone in body frame (3, m/s); zeros when the slot is empty
26:33   projectile slot 1, same layout
======  =====================================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from skydodge.simbridge.camera import camera_pose_world, gate_box
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.course import course_bounds, crossing, frame_distance, generate_courses, to_gate_frame
from skydodge.simbridge.dynamics import NumpyPhysics, Physics
from skydodge.simbridge.flight_controller import RateController
from skydodge.simbridge.projectiles import ProjectileState, ballistic_position, closest_approach, launch
from skydodge.simbridge.realism import AirframeDraw, CameraEffects, DelayLine, Estimator, Imu, Rotors, Wind
from skydodge.simbridge.rewards import RewardConfig, reward_terms
from skydodge.skywire.contract import OBS_DIM, PRIV_DIM, STATE_DIM  # noqa: F401 - the contract's sizes
from skydodge.skywire.frames import matrix_to_rpy, quat_to_matrix, rpy_to_quat

STATE_SLICE = slice(0, STATE_DIM)
PRIV_SLICE = slice(STATE_DIM, OBS_DIM)

# Observation bounds; values are clipped to them (they are far outside any flyable state).
_PROJ_HI = [20.0, 20.0, 20.0, 35.0, 60.0, 60.0, 60.0]
OBS_HIGH = np.array([30.0] * 3 + [60.0] * 3 + [np.pi] * 3 + [1.0] * 4 + [50.0] * 3 + [np.pi] * 3 + _PROJ_HI * 2,
                    dtype=np.float32)
OBS_LOW = -OBS_HIGH
OBS_LOW[[22, 29]] = 0.0  # projectile distances

GROUND_CONTACT_M = 0.005  # ground start: within this of the landed height counts as touching the ground
CRASH_CAUSES = ("none", "projectile", "gate", "ground", "tilt", "bounds", "missed")
CAUSE = {name: i for i, name in enumerate(CRASH_CAUSES)}
GEOMETRY_SEGMENTS = 4  # path samples per control step for hit tests
MISSED_GATE_M = 1.0  # this far past the current gate's plane without passing it ends the episode


@dataclass
class StepEvents:
    """What happened in one control step, per env (n,)."""

    gate_passed: np.ndarray
    crash_cause: np.ndarray  # index into CRASH_CAUSES
    success: np.ndarray
    fired: np.ndarray
    avoided: np.ndarray
    terms: dict[str, np.ndarray] = field(default_factory=dict)


def check_action(action: np.ndarray, n: int) -> np.ndarray:
    """Validate a batch of actions: shape (n, 4), finite. Values are clipped to [-1, 1]."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape == (4,) and n == 1:
        a = a[None]
    if a.shape != (n, 4):
        raise ValueError(f"action must have shape ({n}, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[:4].tolist()
        raise ValueError(f"action contains NaN or inf at {bad}; refusing to feed it to the physics")
    return np.clip(a, -1.0, 1.0)


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (faster than np.linalg.norm on small arrays)."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


@lru_cache(maxsize=16)
def _path_samples(n_sub: int) -> np.ndarray:
    return np.unique(np.linspace(0, n_sub, min(n_sub, GEOMETRY_SEGMENTS) + 1).round().astype(np.int64))


def random_start_gates(rng: np.random.Generator, m: int, fraction: float, n_gates: int,
                       phase: int) -> np.ndarray | None:
    """Training's mid-course starts: for each of ``m`` resets, with probability ``fraction`` a gate to
    start at (uniform), else 0 (the pad); None where there are none (fraction 0, or phase 1's hover)."""
    if fraction <= 0.0 or phase == 1:
        return None
    k = rng.integers(0, n_gates, m)
    return np.where(rng.random(m) < fraction, k, 0)


class GateDodgeSim:
    """``n`` gate-and-projectile environments over one physics backend."""

    def __init__(self, world: WorldConfig, n: int, reward: RewardConfig | None = None,
                 physics: Physics | None = None) -> None:
        self.world = world
        self.n = n
        self.reward_cfg = reward or RewardConfig.for_phase(2)
        self.physics = physics if physics is not None else NumpyPhysics(world.airframe, n, world.physics_hz)
        if self.physics.n != n:
            raise ValueError(f"physics backend holds {self.physics.n} drones, expected {n}")
        g = world.course.n_gates
        self.gate_centres = np.zeros((n, g, 3))
        self.gate_yaws = np.zeros((n, g))
        self.gate_idx = np.zeros(n, dtype=np.int64)
        self.target_m = np.zeros((n, 3))  # phase-1 hover target
        self.target_yaw = np.zeros(n)
        self.bounds_lo = np.zeros((n, 2))
        self.bounds_hi = np.zeros((n, 2))
        self.proj = ProjectileState.empty(n, world.projectiles.max_airborne)
        self.t_s = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self.prev_action = np.zeros((n, 4))
        self.prev_dist = np.zeros(n)
        self.gates_passed = np.zeros(n, dtype=np.int64)
        self.fired_total = np.zeros(n, dtype=np.int64)
        self.airborne = np.ones(n, dtype=bool)  # a ground start is not, until it has climbed takeoff_m
        self._path_chunks: list[np.ndarray] = []
        if world.start == "ground":
            self.physics.landed_z_m = world.airframe.collision_radius_m
        real = world.realism
        if real.rotors.active:
            self.physics.rotors = Rotors(real.rotors, n, world.physics_hz)
        if real.airframe.active:  # the physics flies each episode's drawn airframe; the software, world.airframe
            self.physics.frame = AirframeDraw(real.airframe, world.airframe, n)
        # The air's velocity that the drag acts on (the physics steps it, every physics step); drawn per episode.
        self.wind = Wind(real.wind, n, world.physics_hz) if real.wind.active else None
        if self.wind is not None:
            self.physics.wind = self.wind
        # The policy's rate observation is one gyro sample per control step (as the companion reads HIL_SENSOR).
        self.imu = Imu(real.imu, n, world.physics_hz) if real.imu.active else None
        self._last_gyro = np.zeros((n, 3))  # CTBR with IMU errors: the rate the flight controller read last
        # The state estimate (velocity, attitude): the state of delay_steps = q·substeps + r ago is taken r physics
        # steps before the end of each control step and seen q control steps later (state_estimate()).
        self.estimator = Estimator(real.estimator, n, world.physics_hz) if real.estimator.active else None
        if self.estimator is not None:
            q, r = divmod(self.estimator.delay_steps, world.substeps)
            self._est_at = world.substeps - r  # physics steps into a control step: the state the estimate is of
            self._est_line = DelayLine(q, n, 7)
            self._est_seen = np.zeros((n, 7))  # the true (velocity, attitude) the next estimate is of
            self.est_vel_m_s = np.zeros((n, 3))
            self.est_quat_xyzw = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        self._sub = 0  # physics steps since the last control step
        # Camera errors per episode, drawn in both engines (one random stream); the PyBullet world renders with them.
        self.camera_fx = CameraEffects(real.camera, n) if real.camera.active else None
        self.fc = (RateController(world.rate_control, world.airframe, n, world.physics_hz) if world.action == "ctbr"
                   else None)

    # --- reset ------------------------------------------------------------------------------------
    @property
    def phase(self) -> int:
        return self.reward_cfg.phase

    def reset(self, rng: np.random.Generator, idx: np.ndarray | None = None,
              courses: tuple[np.ndarray, np.ndarray] | None = None,
              start_gate: np.ndarray | None = None, noise: bool = True) -> None:
        """Reset envs ``idx`` (all by default): new courses (or the given ones) and start states.

        ``start_gate`` (per reset env) starts the drone just past gate ``k - 1``, aiming at gate ``k``
        (0 = the start pad); training uses it to see every part of a course early on.
        """
        idx = np.arange(self.n) if idx is None else np.asarray(idx)
        m = idx.size
        if m == 0:
            return
        w = self.world
        if courses is None:
            courses = generate_courses(w.course, rng, m)
        self.gate_centres[idx], self.gate_yaws[idx] = courses
        lo, hi = course_bounds(self.gate_centres[idx], w.bounds_margin_m)
        self.bounds_lo[idx], self.bounds_hi[idx] = lo, hi
        k = np.zeros(m, dtype=np.int64) if start_gate is None else np.asarray(start_gate, dtype=np.int64)
        # Start pose: the pad, or just past the previous gate on its axis.
        pos = np.tile([0.0, 0.0, w.course.start_height_m], (m, 1))
        yaw = np.zeros(m)
        vel = np.zeros((m, 3))
        past = k > 0
        if past.any():
            j = idx[past]
            prev_c = self.gate_centres[j, k[past] - 1]
            prev_yaw = self.gate_yaws[j, k[past] - 1]
            normal = np.stack([np.cos(prev_yaw), np.sin(prev_yaw), np.zeros_like(prev_yaw)], axis=1)
            pos[past] = prev_c + normal * rng.uniform(0.3, 1.0, (past.sum(), 1))
            yaw[past] = prev_yaw
            vel[past] = normal * rng.uniform(0.0, 2.0, (past.sum(), 1))
        pn, an, vn = ((w.start_pos_noise_m, w.start_att_noise_deg, w.start_vel_noise_m_s) if noise else (0, 0, 0))
        pos = pos + rng.uniform(-pn, pn, (m, 3))
        rpy = np.stack([np.zeros(m), np.zeros(m), yaw], axis=1) + np.radians(rng.uniform(-an, an, (m, 3)))
        vel = vel + rng.uniform(-vn, vn, (m, 3))
        landed = ~past & (w.start == "ground")
        if landed.any():  # on the pad: same draws as the air start (one random stream), then level and still
            pos[landed, 2] = w.airframe.collision_radius_m
            rpy[landed, :2] = 0.0
            vel[landed] = 0.0
        self.airborne[idx] = ~landed
        if self.physics.rotors is not None:  # spinning at hover in the air, still on the ground
            self.physics.rotors.reset(idx, rng, np.where(landed, 0.0, w.airframe.hover_rpm)[:, None])
        if self.imu is not None:
            self.imu.reset(idx, rng)
        if self.fc is not None:
            self.fc.reset(idx)
        quat = rpy_to_quat(rpy)
        if self.physics.frame is not None:
            self.physics.frame.reset(idx, rng)
        self.physics.set_state(idx, pos, quat, vel, np.zeros((m, 3)))
        if self.camera_fx is not None:
            self.camera_fx.reset(idx, rng)
        if self.estimator is not None:  # as if at the start state all along; its first sample now
            self.estimator.reset(idx, rng)
            self._est_line.reset(idx, np.concatenate([vel, quat], axis=1))
            self._est_seen[idx] = np.concatenate([vel, quat], axis=1)
            self.est_vel_m_s[idx], self.est_quat_xyzw[idx] = self.estimator.corrupt(vel, quat, rng, idx)
        if self.wind is not None:
            self.wind.reset(idx, rng)
        self.gate_idx[idx] = k
        if self.phase == 1:
            self.target_m[idx] = pos + rng.uniform(-1.0, 1.0, (m, 3)) * [1.0, 1.0, 0.5]
            self.target_m[idx, 2] = np.maximum(self.target_m[idx, 2], 0.5)
            self.target_yaw[idx] = rng.uniform(-np.pi / 4, np.pi / 4, m)
        self.proj.clear(idx)
        self.t_s[idx] = 0.0
        self.steps[idx] = 0
        self.prev_action[idx] = 0.0
        self.gates_passed[idx] = 0
        self.fired_total[idx] = 0
        self.prev_dist[idx] = np.linalg.norm(self._target_pos()[idx] - pos, axis=1)

    # --- geometry helpers ---------------------------------------------------------------------------
    def _target_pos(self) -> np.ndarray:
        if self.phase == 1:
            return self.target_m
        gi = np.minimum(self.gate_idx, self.world.course.n_gates - 1)
        return self.gate_centres[np.arange(self.n), gi]

    def _target_yaw(self) -> np.ndarray:
        if self.phase == 1:
            return self.target_yaw
        gi = np.minimum(self.gate_idx, self.world.course.n_gates - 1)
        return self.gate_yaws[np.arange(self.n), gi]

    # --- stepping -------------------------------------------------------------------------------
    def step_physics(self, rpm: np.ndarray, substeps: int) -> None:
        """Advance the physics only (the bridge calls this once per physics tick)."""
        est = self.estimator
        if est is not None and self._sub < self._est_at < self._sub + substeps:  # the estimate's state falls inside
            first = self._est_at - self._sub
            self.step_physics(rpm, first)
            self.step_physics(rpm, substeps - first)
            return
        path = self.physics.step(rpm, substeps)
        self._path_chunks.append(path if not self._path_chunks else path[:, 1:])
        self._sub += substeps
        if est is not None and self._sub == self._est_at:
            ph = self.physics
            self._est_seen = self._est_line.push(np.concatenate([ph.vel_m_s, ph.quat_xyzw], axis=1))

    def step(self, action: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                          np.ndarray, StepEvents]:
        """One control step for all envs: validate, hold the rotor speeds (or track CTBR), run the task logic."""
        a = check_action(action, self.n)
        if self.fc is None:
            self.step_physics(self.world.airframe.action_to_rpm(a), self.world.substeps)
        else:  # CTBR: the flight controller's rate loop and mixer, every physics step
            thrust, rates = self.fc.action_to_setpoint(a)
            for _ in range(self.world.substeps):
                self.step_physics(self.fc.step(thrust, rates, self._gyro(rng)), 1)
        return self.update_task(a, rng)

    def _gyro(self, rng: np.random.Generator) -> np.ndarray:
        """The body rate the flight controller reads this physics step: the gyro's (with its errors) or the truth."""
        rate = self.physics.omega_b_rad_s
        if self.imu is not None:
            self._last_gyro = self.imu.measure(rate, np.zeros((self.n, 3)), rng)[0]
            return self._last_gyro
        return rate

    def update_task(self, action: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray,
                                                                                 np.ndarray, np.ndarray, StepEvents]:
        """Task logic over the physics path since the last call; returns obs, reward, term., trunc., events.

        The episode-end checks run in order, the first that holds names the cause: projectile hit,
        gate frame, ground, tilt, bounds, missed gate.
        """
        w, ph = self.world, self.physics
        path = np.concatenate(self._path_chunks, axis=1) if len(self._path_chunks) > 1 else self._path_chunks[0]
        self._path_chunks = []
        self._sub = 0
        n_sub = path.shape[1] - 1
        t_prev = self.t_s.copy()
        self.t_s = self.t_s + n_sub * w.physics_dt_s
        self.steps += 1
        pos = ph.pos_m
        r_wb = quat_to_matrix(ph.quat_xyzw)
        # Geometry is checked on a few samples of the path (every <= 4.2 ms at the defaults).
        sample = _path_samples(n_sub)
        path = path[:, sample]
        cause = np.zeros(self.n, dtype=np.int64)
        gone = self._projectile_hits(path, t_prev, sample, cause)
        passed, missed = self._gate_checks(path, pos, cause)
        self._body_checks(path, pos, r_wb, missed, cause)
        crashed = cause != 0
        passed &= ~crashed
        progress, dist_now, success = self._advance_gates(passed, pos)
        # Launch new projectiles where the episode goes on.
        alive = ~crashed & ~success
        fired = launch(self.proj, w.projectiles, w.camera, rng, self.t_s, pos, ph.quat_xyzw, ph.vel_m_s) & alive
        self.proj.active[~alive] = False
        self.fired_total += fired
        terms = self._reward_terms(action, pos, r_wb, progress, dist_now, passed, crashed)
        reward = sum(terms.values())
        self.prev_action = action
        terminated = crashed | success
        truncated = (self.steps >= w.max_episode_steps) & ~terminated
        events = StepEvents(gate_passed=passed, crash_cause=cause, success=success, fired=fired,
                            avoided=gone.sum(axis=1), terms=terms)
        if self.estimator is not None:  # this control step's estimate sample (of the state delay_steps ago)
            self.est_vel_m_s, self.est_quat_xyzw = self.estimator.corrupt(self._est_seen[:, :3], self._est_seen[:, 3:],
                                                                          rng)
        obs = self.observe(r_wb)
        if self.imu is not None and self.fc is not None:  # the gyro sample the flight controller read last
            obs[:, 3:6] = self._last_gyro
        elif self.imu is not None:  # one gyro sample per control step
            obs[:, 3:6] = self.imu.measure(obs[:, 3:6], np.zeros((self.n, 3)), rng, elapsed_s=w.ctrl_dt_s)[0]
        return obs, reward, terminated, truncated, events

    def _projectile_hits(self, path: np.ndarray, t_prev: np.ndarray, sample: np.ndarray,
                         cause: np.ndarray) -> np.ndarray:
        """Closest approach along both paths over the step: hits end the episode (``cause``); projectiles
        past their intercept or landed are retired. Returns the retired ones (n, k) (avoided)."""
        pc, dt = self.world.projectiles, self.world.physics_dt_s
        gone = np.zeros_like(self.proj.active)
        if not self.proj.active.any():
            return gone
        r_sum = self.world.airframe.collision_radius_m + pc.radius_m
        tau = (t_prev[:, None] + dt * sample[None, :])[:, None, :] - self.proj.t0[:, :, None]
        proj_path = ballistic_position(self.proj.p0[:, :, None], self.proj.v0[:, :, None], tau)
        hit = self.proj.active & (closest_approach(path, proj_path) < r_sum)
        age = self.t_s[:, None] - self.proj.t0
        landed = proj_path[:, :, -1, 2] < pc.radius_m
        gone = self.proj.active & ~hit & ((age > self.proj.t_hit + pc.pass_margin_s) | landed)
        self.proj.active &= ~(hit | gone)
        cause[hit.any(axis=1)] = CAUSE["projectile"]
        return gone

    def _gate_checks(self, path: np.ndarray, pos: np.ndarray, cause: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame contact of the current gate and of the gate nearest the drone (``cause``), passes through
        the current gate's opening, and flying past it. Returns (passed, missed), each (n,)."""
        if self.phase == 1:
            return np.zeros(self.n, dtype=bool), np.zeros(self.n, dtype=bool)
        cc, rows = self.world.course, np.arange(self.n)
        gi = np.minimum(self.gate_idx, cc.n_gates - 1)
        d_gates = self.gate_centres - pos[:, None]
        near = np.argmin(np.einsum("ngi,ngi->ng", d_gates, d_gates), axis=1)
        local = to_gate_frame(path, self.gate_centres[rows, gi], self.gate_yaws[rows, gi])
        r_drone = self.world.airframe.collision_radius_m
        frame_hit = (frame_distance(local, cc) < r_drone).any(axis=1)
        if (near != gi).any():
            local_near = to_gate_frame(path, self.gate_centres[rows, near], self.gate_yaws[rows, near])
            frame_hit |= (frame_distance(local_near, cc) < r_drone).any(axis=1)
        _, inside = crossing(local[:, :-1], local[:, 1:], cc)
        passed = inside.any(axis=1) & (self.gate_idx < cc.n_gates)
        missed = (local[:, -1, 0] > MISSED_GATE_M) & ~passed
        cause[frame_hit & (cause == 0)] = CAUSE["gate"]
        return passed, missed

    def _body_checks(self, path: np.ndarray, pos: np.ndarray, r_wb: np.ndarray, missed: np.ndarray,
                     cause: np.ndarray) -> None:
        """Ground, tilt, bounds, then a missed gate, each where no earlier cause holds."""
        w = self.world
        low_m = path[:, :, 2].min(axis=1)
        if w.start == "air":
            cause[(low_m < w.airframe.collision_radius_m) & (cause == 0)] = CAUSE["ground"]
        else:  # landed until it has climbed takeoff_m; then back on the ground (within contact slop) is a crash
            rest_m = w.airframe.collision_radius_m
            cause[self.airborne & (low_m < rest_m + GROUND_CONTACT_M) & (cause == 0)] = CAUSE["ground"]
            self.airborne |= path[:, :, 2].max(axis=1) > rest_m + w.takeoff_m
        cause[(r_wb[:, 2, 2] < np.cos(np.radians(w.tilt_limit_deg))) & (cause == 0)] = CAUSE["tilt"]
        out = ((pos[:, :2] < self.bounds_lo) | (pos[:, :2] > self.bounds_hi)).any(axis=1) | (pos[:, 2] > w.ceiling_m)
        cause[out & (cause == 0)] = CAUSE["bounds"]
        cause[missed & (cause == 0)] = CAUSE["missed"]

    def _advance_gates(self, passed: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Progress towards the target that was current during this step, then the next gate where one was
        passed. Returns (progress m, distance to the target m, success), each (n,)."""
        dist_now = _norm(self._target_pos() - pos)
        progress = self.prev_dist - dist_now
        self.gate_idx += passed
        self.gates_passed += passed
        success = self.gate_idx >= self.world.course.n_gates if self.phase > 1 else np.zeros(self.n, dtype=bool)
        self.prev_dist = np.where(passed, _norm(self._target_pos() - pos), dist_now) if passed.any() else dist_now
        return progress, dist_now, success

    def _reward_terms(self, action: np.ndarray, pos: np.ndarray, r_wb: np.ndarray, progress: np.ndarray,
                      dist_now: np.ndarray, passed: np.ndarray, crashed: np.ndarray) -> dict[str, np.ndarray]:
        w, ph = self.world, self.physics
        r_sum = w.airframe.collision_radius_m + w.projectiles.radius_m
        gap = _norm(self.proj.position(self.t_s) - pos[:, None]) - r_sum
        gate_cos = np.zeros(self.n)
        if self.reward_cfg.perception > 0.0:
            eye, r_wc = camera_pose_world(pos, ph.quat_xyzw, w.camera, r_wb)
            to_gate = self._target_pos() - eye
            gate_cos = np.einsum("ni,ni->n", r_wc[:, :, 2], to_gate) / np.maximum(np.linalg.norm(to_gate, axis=1), 1e-6)
        return reward_terms(self.reward_cfg, progress_m=progress, dist_m=dist_now, passed=passed, crashed=crashed,
                            proj_gap_m=gap, proj_active=self.proj.active, omega_b_rad_s=ph.omega_b_rad_s,
                            gate_cos=gate_cos, action_delta=action - self.prev_action)

    # --- observation --------------------------------------------------------------------------------
    def observe(self, r_wb: np.ndarray | None = None) -> np.ndarray:
        """The privileged observation (n, 33); see the module docstring for the layout. With a state estimate
        (``realism.estimator``) velocity and attitude are its latest sample; the privileged part is the truth."""
        ph = self.physics
        q = ph.quat_xyzw
        if r_wb is None:
            r_wb = quat_to_matrix(q)
        obs = np.zeros((self.n, OBS_DIM))
        obs[:, 0:3] = ph.vel_m_s
        obs[:, 3:6] = ph.omega_b_rad_s
        obs[:, 6:9] = matrix_to_rpy(r_wb)
        if self.estimator is not None:
            obs[:, 0:3] = self.est_vel_m_s
            obs[:, 6:9] = matrix_to_rpy(quat_to_matrix(self.est_quat_xyzw))
        obs[:, 9:13] = self.prev_action
        obs[:, 13:16] = np.einsum("nji,nj->ni", r_wb, self._target_pos() - ph.pos_m)
        # Gate orientation in the body frame: R_wb^T Rz(yaw_gate).
        tyaw = self._target_yaw()
        r_gate = np.zeros((self.n, 3, 3))
        r_gate[:, 0, 0] = r_gate[:, 1, 1] = np.cos(tyaw)
        r_gate[:, 1, 0] = np.sin(tyaw)
        r_gate[:, 0, 1] = -r_gate[:, 1, 0]
        r_gate[:, 2, 2] = 1.0
        obs[:, 16:19] = matrix_to_rpy(np.einsum("nji,njk->nik", r_wb, r_gate))
        active = self.proj.active
        if active.any():
            p = self.proj.position(self.t_s) - ph.pos_m[:, None]
            v = self.proj.velocity(self.t_s) - ph.vel_m_s[:, None]
            p_b = np.einsum("nji,nkj->nki", r_wb, p)
            v_b = np.einsum("nji,nkj->nki", r_wb, v)
            for k in range(active.shape[1]):
                base = 19 + 7 * k
                on = active[:, k]
                obs[on, base:base + 3] = p_b[on, k]
                obs[on, base + 3] = np.linalg.norm(p_b[on, k], axis=1)
                obs[on, base + 4:base + 7] = v_b[on, k]
        return np.clip(obs, OBS_LOW, OBS_HIGH).astype(np.float32)

    def current_gate_in_view(self) -> np.ndarray:
        """(n,) whether the current gate (phase 1: never) projects into the camera image."""
        out = np.zeros(self.n, dtype=bool)
        if self.phase == 1:
            return out
        cam, g_max = self.world.camera, self.world.course.n_gates
        eye, r_wc = camera_pose_world(self.physics.pos_m, self.physics.quat_xyzw, cam)
        for i in range(self.n):
            g = int(self.gate_idx[i])
            if g < g_max:
                out[i] = gate_box(self.gate_centres[i, g], float(self.gate_yaws[i, g]), eye[i], r_wc[i], cam,
                                  self.world.course) is not None
        return out

    def projectile_positions(self) -> np.ndarray:
        """Current positions (n, k, 3) of all slots (only ``proj.active`` ones are airborne)."""
        return self.proj.position(self.t_s)

"""The PyBullet world: the reference engine for rendering, SITL and final evaluation.

:class:`PyBulletPhysics` is a physics backend for :class:`~skydodge.simbridge.sim.GateDodgeSim` with one
drone: Bullet integrates the rigid body (default damping off, the airframe's inertia), the rotor
wrench and drag (on the velocity relative to the air, with ``realism.wind``) are applied as external force and
torque in the world frame at every physics step.
Gates have collision shapes, so contacts are physical too; the task's crash logic is the shared
geometric one so both engines end episodes identically.

:class:`PyBulletWorld` wraps the simulator and adds the forward camera: RGB frames from Bullet's
TinyRenderer (CPU, no display needed) plus ground-truth boxes computed by projecting the world's
geometry (:mod:`skydodge.simbridge.camera`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from skydodge.simbridge.airframe import Airframe
from skydodge.simbridge.camera import CLASS_NAMES, camera_pose_world, sphere_box
from skydodge.simbridge.config import CameraConfig, WorldConfig
from skydodge.simbridge.dynamics import held_by_ground
from skydodge.simbridge.realism import FrameStream
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.skywire.frames import quat_to_matrix

log = logging.getLogger(__name__)

GATE_RGBA = (0.95, 0.35, 0.05, 1.0)
PROJECTILE_RGBA = (0.95, 0.9, 0.1, 1.0)
DRONE_RGBA = (0.2, 0.2, 0.25, 1.0)
PARK_M = (0.0, 0.0, -50.0)  # where inactive projectiles wait, out of view


@dataclass
class Frame:
    """A rendered camera frame and its ground truth."""

    rgb: np.ndarray  # (H, W, 3) uint8
    boxes: np.ndarray  # (k, 4) float32 pixel boxes x0, y0, x1, y1
    classes: np.ndarray  # (k,) int64 indices into CLASS_NAMES
    time_s: float


class PyBulletPhysics:
    """One drone in a PyBullet DIRECT session, with the course's gates and projectile bodies."""

    n = 1

    def __init__(self, world: WorldConfig, gui: bool = False) -> None:
        import pybullet as pb  # its build banner goes to stderr, not stdout
        import pybullet_data

        self._pb = pb
        self.world = world
        self.airframe: Airframe = world.airframe
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        c = self.client
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(world.physics_dt_s, physicsClientId=c)
        pb.loadURDF("plane.urdf", physicsClientId=c)
        af = self.airframe
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=af.collision_radius_m, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[af.arm_m, af.arm_m, 0.01], rgbaColor=DRONE_RGBA,
                                   physicsClientId=c)
        self.drone = pb.createMultiBody(af.mass_kg, col, vis, [0, 0, 1], physicsClientId=c)
        pb.changeDynamics(self.drone, -1, linearDamping=0.0, angularDamping=0.0,
                          localInertiaDiagonal=list(af.inertia_diag_kg_m2), physicsClientId=c)
        self.gates = [self._make_gate() for _ in range(world.course.n_gates)]
        pr = world.projectiles.radius_m
        pvis = pb.createVisualShape(pb.GEOM_SPHERE, radius=pr, rgbaColor=PROJECTILE_RGBA, physicsClientId=c)
        self.projectiles = [pb.createMultiBody(0.0, -1, pvis, PARK_M, physicsClientId=c)
                            for _ in range(world.projectiles.max_airborne)]
        self.pos_m = np.zeros((1, 3))
        self.quat_xyzw = np.array([[0.0, 0.0, 0.0, 1.0]])
        self.vel_m_s = np.zeros((1, 3))
        self.omega_b_rad_s = np.zeros((1, 3))
        self.accel_m_s2 = np.zeros((1, 3))
        self.landed_z_m: float | None = None
        self.rotors = None  # simbridge.realism.Rotors, set by GateDodgeSim for a world with rotor dynamics
        self.frame = None  # simbridge.realism.AirframeDraw, set by GateDodgeSim for a world with drawn airframes
        self.wind = None  # simbridge.realism.Wind, set by GateDodgeSim for a world with wind
        self.camera_turn: np.ndarray | None = None  # the camera's mounting error (realism.camera), per episode

    def _make_gate(self) -> int:
        """A square frame of four boxes; a static multibody, placed later by :meth:`place_gates`."""
        pb, c, cc = self._pb, self.client, self.world.course
        h_in = cc.gate_opening_m / 2
        wbar = cc.gate_frame_width_m
        half_len = h_in + wbar
        d = cc.gate_depth_m / 2
        # Bars in gate coordinates (along=x, lateral=y, up=z): top, bottom, left, right.
        bars = [([d, half_len, wbar / 2], [0, 0, h_in + wbar / 2]), ([d, half_len, wbar / 2], [0, 0, -h_in - wbar / 2]),
                ([d, wbar / 2, h_in], [0, h_in + wbar / 2, 0]), ([d, wbar / 2, h_in], [0, -h_in - wbar / 2, 0])]
        cols = [pb.createCollisionShape(pb.GEOM_BOX, halfExtents=he, collisionFramePosition=p, physicsClientId=c)
                for he, p in bars]
        viss = [pb.createVisualShape(pb.GEOM_BOX, halfExtents=he, visualFramePosition=p, rgbaColor=GATE_RGBA,
                                     physicsClientId=c) for he, p in bars]
        # One base + three fixed links keeps the gate a single body id.
        return pb.createMultiBody(0.0, cols[0], viss[0], [0, 0, -10],
                                  linkMasses=[0.0] * 3, linkCollisionShapeIndices=cols[1:],
                                  linkVisualShapeIndices=viss[1:], linkPositions=[[0, 0, 0]] * 3,
                                  linkOrientations=[[0, 0, 0, 1]] * 3, linkInertialFramePositions=[[0, 0, 0]] * 3,
                                  linkInertialFrameOrientations=[[0, 0, 0, 1]] * 3, linkParentIndices=[0] * 3,
                                  linkJointTypes=[pb.JOINT_FIXED] * 3, linkJointAxis=[[0, 0, 1]] * 3,
                                  physicsClientId=c)

    def place_gates(self, centres: np.ndarray, yaws: np.ndarray) -> None:
        pb = self._pb
        for body, c, yaw in zip(self.gates, centres, yaws):
            pb.resetBasePositionAndOrientation(body, c.tolist(), [0, 0, np.sin(yaw / 2), np.cos(yaw / 2)],
                                               physicsClientId=self.client)

    def place_projectiles(self, positions: np.ndarray, active: np.ndarray) -> None:
        pb = self._pb
        for body, p, on in zip(self.projectiles, positions, active):
            pb.resetBasePositionAndOrientation(body, p.tolist() if on else PARK_M, [0, 0, 0, 1],
                                               physicsClientId=self.client)

    def set_state(self, idx: np.ndarray, pos_m: np.ndarray, quat_xyzw: np.ndarray, vel_m_s: np.ndarray,
                  omega_b_rad_s: np.ndarray) -> None:
        pb = self._pb
        pos, q = np.asarray(pos_m).reshape(3), np.asarray(quat_xyzw).reshape(4)
        v, w_b = np.asarray(vel_m_s).reshape(3), np.asarray(omega_b_rad_s).reshape(3)
        w_world = quat_to_matrix(q) @ w_b
        if self.frame is not None:  # this episode's airframe (drawn before the state is set)
            pb.changeDynamics(self.drone, -1, mass=float(self.frame.mass_kg[0]),
                              localInertiaDiagonal=self.frame.inertia_kg_m2[0].tolist(), physicsClientId=self.client)
        pb.resetBasePositionAndOrientation(self.drone, pos.tolist(), q.tolist(), physicsClientId=self.client)
        pb.resetBaseVelocity(self.drone, v.tolist(), w_world.tolist(), physicsClientId=self.client)
        self.pos_m[0], self.quat_xyzw[0], self.vel_m_s[0], self.omega_b_rad_s[0] = pos, q, v, w_b
        self.accel_m_s2[0] = 0.0

    def step(self, rpm: np.ndarray, substeps: int) -> np.ndarray:
        pb, c, af, body, fr = self._pb, self.client, self.airframe, self.drone, self.frame
        thrust, torque_b = self._wrench(np.asarray(rpm).reshape(4))
        thrust, tx, ty, tz = float(thrust), *torque_b.tolist()
        drag = af.drag_kg_s if fr is None else float(fr.drag_kg_s[0])
        path = np.empty((1, substeps + 1, 3))
        path[0, 0] = self.pos_m[0]
        pos, (x, y, z, w) = self.pos_m[0].tolist(), self.quat_xyzw[0].tolist()
        v = self.vel_m_s[0].tolist()
        v0 = v
        w_world = (quat_to_matrix(self.quat_xyzw[0]) @ self.omega_b_rad_s[0]).tolist()
        weight = af.weight_n if fr is None else float(fr.weight_n[0])
        wind, air = self.wind, (0.0, 0.0, 0.0)  # the air's velocity (still air: v − 0.0 is v, bit for bit)
        for k in range(substeps):
            if self.rotors is not None:  # the acting rotor speeds change every physics step
                thrust_a, torque_a = self._wrench(self.rotors.step(np.asarray(rpm).reshape(1, 4))[0])
                thrust, tx, ty, tz = float(thrust_a), *torque_a.tolist()
            if wind is not None:  # every physics step, held on the ground or not (one stream, as the numpy engine)
                air = wind.step()[0].tolist()
            # Rotation matrix columns from the quaternion, written out: this loop is the hot path.
            r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
            r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
            r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
            if self.landed_z_m is not None and held_by_ground(pos[2], thrust * r22, weight, self.landed_z_m):
                if any(v) or any(w_world):  # touched down: the ground stops it (Bullet's contact would bounce)
                    pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
                v0 = v = w_world = (0.0, 0.0, 0.0)
                path[0, k + 1] = pos
                continue
            force = [thrust * r02 - drag * (v[0] - air[0]), thrust * r12 - drag * (v[1] - air[1]),
                     thrust * r22 - drag * (v[2] - air[2])]
            torque = [r00 * tx + r01 * ty + r02 * tz, r10 * tx + r11 * ty + r12 * tz, r20 * tx + r21 * ty + r22 * tz]
            pb.applyExternalForce(body, -1, force, pos, pb.WORLD_FRAME, physicsClientId=c)
            pb.applyExternalTorque(body, -1, torque, pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            pos, (x, y, z, w) = pb.getBasePositionAndOrientation(body, physicsClientId=c)
            v0 = v
            v, w_world = pb.getBaseVelocity(body, physicsClientId=c)
            path[0, k + 1] = pos
        self.pos_m[0] = pos
        self.quat_xyzw[0] = (x, y, z, w)
        self.vel_m_s[0] = v
        r = quat_to_matrix(self.quat_xyzw[0])
        self.omega_b_rad_s[0] = r.T @ np.asarray(w_world)
        self.accel_m_s2[0] = (np.asarray(v) - np.asarray(v0)) / self.world.physics_dt_s
        return path

    def _wrench(self, rpm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Thrust () and body torque (3,) of rotor speeds (4,), on this episode's airframe."""
        thrust_n, torque_b = self.airframe.wrench_body(rpm)
        if self.frame is None:
            return thrust_n, torque_b
        thrust_n, torque_b = self.frame.scale_wrench(np.reshape(thrust_n, 1), torque_b[None])
        return thrust_n[0], torque_b[0]

    def camera_pose(self, cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
        """The camera's centre (3,) and world-from-camera rotation (3, 3), with the mounting error if any."""
        eye, r_wc = camera_pose_world(self.pos_m[0], self.quat_xyzw[0], cam)
        return (eye, r_wc) if self.camera_turn is None else (eye, r_wc @ self.camera_turn)

    def render(self, cfg_world: WorldConfig, segmentation: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """RGB frame (H, W, 3) uint8 from the drone's forward camera; with ``segmentation``, also the
        (H, W) body id seen at each pixel (-1: background)."""
        pb, cam = self._pb, cfg_world.camera
        eye, r_wc = self.camera_pose(cam)
        target = eye + r_wc[:, 2]
        up = -r_wc[:, 1]
        view = pb.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist(), physicsClientId=self.client)
        proj = pb.computeProjectionMatrixFOV(cam.vfov_deg, cam.width_px / cam.height_px, cam.near_m, cam.far_m,
                                             physicsClientId=self.client)
        flags = 0 if segmentation else pb.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = pb.getCameraImage(cam.width_px, cam.height_px, view, proj, renderer=pb.ER_TINY_RENDERER,
                                               flags=flags, physicsClientId=self.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height_px, cam.width_px, 4)[:, :, :3]
        if not segmentation:
            return rgb
        seg = np.asarray(seg, dtype=np.int64).reshape(cam.height_px, cam.width_px)
        return rgb, np.where(seg >= 0, seg & ((1 << 24) - 1), -1)  # low 24 bits: body id (links above)

    def close(self) -> None:
        if self.client is not None and self._pb.isConnected(self.client):
            self._pb.disconnect(self.client)
        self.client = None


class PyBulletWorld(GateDodgeSim):
    """The task on the PyBullet engine, one drone, with the forward camera."""

    def __init__(self, world: WorldConfig, reward: RewardConfig | None = None, gui: bool = False) -> None:
        self.bullet = PyBulletPhysics(world, gui=gui)
        super().__init__(world, 1, reward, physics=self.bullet)
        cam = world.realism.camera
        self.stream = FrameStream(cam.latency_ticks(world.ctrl_hz), cam.blur) if self.camera_fx is not None else None

    def reset(self, rng: np.random.Generator, idx: np.ndarray | None = None, **kwargs) -> None:  # type: ignore[override]
        super().reset(rng, idx, **kwargs)
        self.bullet.place_gates(self.gate_centres[0], self.gate_yaws[0])
        self.bullet.place_projectiles(self.projectile_positions()[0], self.proj.active[0])
        if self.camera_fx is not None:  # this episode's camera: its mounting error, an empty stream
            self.bullet.camera_turn = self.camera_fx.turn(0)
            self.stream.reset()

    def camera_rgb(self) -> np.ndarray:
        """The frame (H, W, 3) uint8 the onboard camera delivers at this control tick (call once per tick): the
        render, blurred, ``latency`` ticks late, through the gain, contrast and noise (``realism.camera``)."""
        rgb = self.bullet.render(self.world)
        return rgb if self.camera_fx is None else self.camera_fx.apply(self.stream.push(rgb), 0)

    def camera_frame(self) -> Frame:
        """:meth:`render_frame` as a policy gets it at this control tick (call once per tick): the pixels of
        :meth:`camera_rgb`; the labels are those of the current render."""
        if self.camera_fx is None:
            return self.render_frame()
        f = self.render_frame(photometric=False)
        f.rgb = self.camera_fx.apply(self.stream.push(f.rgb), 0)
        return f

    def render_frame(self, photometric: bool = True) -> Frame:
        """Render the camera and label it from ground truth (with ``realism.camera``: its mounting error and,
        unless ``photometric`` is False, its gain, contrast and noise; never late or blurred: see
        :meth:`camera_frame`).

        Gates (current, next, others) get the box of the pixels the renderer's segmentation gives
        them, i.e. of what is visible: a gate cut by the image border or seen edge-on is boxed where
        it shows. Projectiles that show at all get the box of their projected sphere (exact, even
        when only a pixel or two is drawn).
        """
        w = self.world
        self.bullet.place_projectiles(self.projectile_positions()[0], self.proj.active[0])
        rgb, seg = self.bullet.render(w, segmentation=True)
        eye, r_wc = self.bullet.camera_pose(w.camera)
        boxes, classes = [], []
        gi = int(self.gate_idx[0])
        min_px = w.camera.min_box_px
        if self.phase > 1:
            for g in range(gi, w.course.n_gates):
                ys, xs = np.nonzero(seg == self.bullet.gates[g])
                if xs.size and xs.max() + 1 - xs.min() >= min_px and ys.max() + 1 - ys.min() >= min_px:
                    boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
                    classes.append(CLASS_NAMES.index({gi: "gate_current", gi + 1: "gate_next"}.get(g, "gate_other")))
        for body, p, on in zip(self.bullet.projectiles, self.projectile_positions()[0], self.proj.active[0]):
            if on and (seg == body).any():
                b = sphere_box(p, w.projectiles.radius_m, eye, r_wc, w.camera)
                if b is not None:
                    boxes.append(b)
                    classes.append(CLASS_NAMES.index("projectile"))
        if photometric and self.camera_fx is not None:
            rgb = self.camera_fx.apply(rgb, 0)
        return Frame(rgb=rgb, boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                     classes=np.asarray(classes, np.int64), time_s=float(self.t_s[0]))

    def render_chase(self, width: int = 320, height: int = 240, back_m: float = 1.2, up_m: float = 0.5,
                     fov_deg: float = 60.0) -> np.ndarray:
        """RGB frame (H, W, 3) from a chase camera behind and above the drone, along its heading (videos)."""
        b = self.bullet
        pb = b._pb
        b.place_projectiles(self.projectile_positions()[0], self.proj.active[0])
        pos = self.physics.pos_m[0]
        r = quat_to_matrix(self.physics.quat_xyzw[0])
        yaw = float(np.arctan2(r[1, 0], r[0, 0]))
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        eye = pos - back_m * fwd + np.array([0.0, 0.0, up_m])
        view = pb.computeViewMatrix(eye.tolist(), (pos + 0.5 * fwd).tolist(), [0, 0, 1], physicsClientId=b.client)
        proj = pb.computeProjectionMatrixFOV(fov_deg, width / height, 0.05, 60.0, physicsClientId=b.client)
        _, _, rgba, _, _ = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER,
                                             flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=b.client)
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]

    def close(self) -> None:
        self.bullet.close()

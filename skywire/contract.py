"""The sizes and field meanings every side agrees on: the simulator, the networks, the exported graphs, the companion.

Defined once here; the other packages import them. The field lists name each input value with its
frame and unit (the ONNX graphs carry them as metadata, so a graph says what it reads).
"""

from __future__ import annotations

# s_t: the drone's state as the policies read it (simbridge.sim builds it, companion.state decodes it).
STATE_FIELDS: tuple[str, ...] = (
    "vel_enu_x_m_s", "vel_enu_y_m_s", "vel_enu_z_m_s",
    "omega_flu_x_rad_s", "omega_flu_y_rad_s", "omega_flu_z_rad_s",
    "roll_enu_flu_rad", "pitch_enu_flu_rad", "yaw_enu_flu_rad",
    "prev_action_0", "prev_action_1", "prev_action_2", "prev_action_3",
)
# The teacher's privileged vector: the current gate's pose and two projectiles, in the drone's body frame.
_PROJECTILE = ("rel_pos_flu_x_m", "rel_pos_flu_y_m", "rel_pos_flu_z_m", "distance_m",
               "rel_vel_flu_x_m_s", "rel_vel_flu_y_m_s", "rel_vel_flu_z_m_s")
PRIV_FIELDS: tuple[str, ...] = (
    "gate_rel_pos_flu_x_m", "gate_rel_pos_flu_y_m", "gate_rel_pos_flu_z_m",
    "gate_rel_roll_rad", "gate_rel_pitch_rad", "gate_rel_yaw_rad",
) + tuple(f"projectile{i}_{f}" for i in (0, 1) for f in _PROJECTILE)

STATE_DIM = len(STATE_FIELDS)  # 13
PRIV_DIM = len(PRIV_FIELDS)  # 20
OBS_DIM = STATE_DIM + PRIV_DIM  # the teacher's observation (33)
ACTION_DIM = 4  # normalised rotor commands in [-1, 1], PX4 quad-X order
Z_DIM = 8  # the teacher's extrinsic latent z_t
EMBED_DIM = 128  # the detector's frame embedding
FEATURE_DIM = STATE_DIM + EMBED_DIM  # one step of a vision policy's history: s_t ⊕ embedding
IMAGE_HW = (120, 160)  # the camera frame the detector reads (height, width) px
HISTORY_STEPS = 12  # k: control steps a vision policy remembers (0.5 s at 24 Hz)

# What each graph input means (written into the ONNX metadata and the cards).
INPUT_MEANINGS: dict[str, str] = {
    "state": "s_t (B, 13): " + ", ".join(STATE_FIELDS) + "; raw units, the graph scales them itself",
    "privileged": "(B, 20): " + ", ".join(PRIV_FIELDS) + "; zero-padded when a projectile is absent",
    "image": f"(B, 3, {IMAGE_HW[0]}, {IMAGE_HW[1]}) RGB in [0, 1], rows top to bottom, forward camera",
    "history": f"(B, k, {FEATURE_DIM}): the last k steps of s_t ⊕ the detector's {EMBED_DIM}-d embedding, oldest first",
    "past": f"(B, k - 1, {FEATURE_DIM}): the history before this step (the graph's own next_past of the last tick)",
    "fresh": "(B, 1): 1 at an episode's first step (the history is then this step repeated), else 0",
    "z": f"(B, {Z_DIM}): the teacher's extrinsic latent (or the DDM's estimate of it)",
}

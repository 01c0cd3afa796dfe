"""skydodge's world: PyBullet gates-and-projectiles simulator, batched training engine, envs, SITL bridge.

Importing the package only registers ``skydodge/GateDodge-v0`` with gymnasium (the env module and
PyBullet load when the env is made).
"""

from gymnasium.envs.registration import register, registry

if "skydodge/GateDodge-v0" not in registry:
    register(id="skydodge/GateDodge-v0", entry_point="skydodge.simbridge.envs:GateDodgeEnv")

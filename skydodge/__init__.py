"""skydodge: a quadrotor that flies gates and dodges projectiles from one camera and an IMU.

One import namespace for the project's packages (the repository keeps them as top-level folders):
``skydodge.skywire`` (the wire contract), ``skydodge.simbridge`` (the world and the SITL bridge),
``skydodge.companion`` (the onboard process), ``skydodge.policies`` (networks, training, evaluation,
the shipped zoo) and ``skydodge.tools`` (the command line).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("skydodge")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

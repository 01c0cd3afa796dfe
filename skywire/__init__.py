"""The contract shared by the simulator and the onboard companion.

Frame and unit conversions (:mod:`skydodge.skywire.frames`), the MAVLink dialect and its loader, the camera
stream's frame header, and config-file loading. Numpy, pydantic and pymavlink only: no torch, no
PyBullet, so a drone can import it.
"""

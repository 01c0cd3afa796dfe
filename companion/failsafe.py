"""The failsafe: what the companion commands when it must not trust its inputs, and the log of why.

Triggers (checked by the loop, :mod:`skydodge.companion.app`): no IMU sample for longer than
``imu_timeout_s``; a control tick whose attitude/velocity estimate is missing or stale; a vision
policy's tick without a camera frame; a privileged policy's tick without the privileged vector; a
policy output that is not finite. The safe command is either ``cut`` (disarmed: every rotor off)
or ``hover`` (armed, every rotor at the hover command). Entering and leaving are logged, with the
reason; the loop never keeps flying the last command on stale data.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


class Failsafe:
    def __init__(self, mode: str, hover_command: float) -> None:
        if mode not in ("cut", "hover"):
            raise ValueError(f"failsafe must be 'cut' or 'hover', got {mode!r}")
        self.mode = mode
        self.hover_command = hover_command
        self.active = False
        self.reason = ""
        self.entries = 0
        self.by_reason: dict[str, int] = {}

    def trigger(self, reason: str) -> None:
        kind = reason.split(":")[0]
        if not self.active or kind != self.reason.split(":")[0]:
            self.entries += 1
            self.by_reason[kind] = self.by_reason.get(kind, 0) + 1
            log.warning("FAILSAFE (%s): %s", self.mode, reason)
        self.active = True
        self.reason = reason

    def clear(self) -> None:
        if self.active:
            log.warning("failsafe cleared (was: %s)", self.reason)
        self.active = False
        self.reason = ""

    def command(self) -> tuple[tuple[float, float, float, float], bool]:
        """(rotor commands u, armed) of the safe action."""
        if self.mode == "cut":
            return (0.0, 0.0, 0.0, 0.0), False
        h = self.hover_command
        return (h, h, h, h), True

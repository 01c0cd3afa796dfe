"""Building a policy for the evaluator or the flight commands from its name."""

from __future__ import annotations

from pathlib import Path

from skydodge.simbridge.config import WorldConfig


def build_policy(name: str, runtime: str = "torch", zoo: str | Path | None = None,
                 world: WorldConfig | None = None):  # noqa: ANN201 - a rollout Policy
    if name == "scripted":
        from skydodge.simbridge.rollout import ObsPolicy
        from skydodge.simbridge.scripted import ScriptedController

        return ObsPolicy(ScriptedController((world or WorldConfig()).airframe))
    from skydodge.companion.runtime import make_policy

    return make_policy(name, runtime, Path(zoo) if zoo else None)

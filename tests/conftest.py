"""Shared fixtures: a randomly initialised teacher in a tmp zoo (tests never depend on trained weights)."""

from pathlib import Path

import pytest

TEST_SIGNING_KEY = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"


def make_teacher_zoo(zoo: Path, seed: int = 0) -> Path:
    """Save a random TeacherPolicy in save_teacher's .pt format into ``zoo`` and export it to ONNX."""
    import torch
    from skydodge.policies.export import export_policy
    from skydodge.policies.networks import TeacherPolicy
    from skydodge.simbridge.config import WorldConfig

    zoo.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    torch.save({"kind": "teacher", "state_dict": TeacherPolicy().state_dict(),
                "world": WorldConfig().model_dump(mode="json"), "train_config": {},
                "meta": {"note": "random init (tests)"}}, zoo / "teacher.pt")
    export_policy("teacher", zoo, zoo)
    return zoo


@pytest.fixture(scope="session")
def teacher_zoo(tmp_path_factory) -> Path:
    return make_teacher_zoo(tmp_path_factory.mktemp("zoo"))

"""Shared fixtures: a randomly initialised teacher in a tmp zoo (tests never depend on trained weights)."""

import os
from pathlib import Path

import pytest

TEST_SIGNING_KEY = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"


def pytest_configure(config):  # noqa: ANN001, ARG001 - pytest hook
    """Under pytest-xdist (``make test`` runs two workers on two cores) each worker computes on one core:
    two workers' torch thread pools on the same two cores wait on each other (a DDM training test took
    212 s instead of 19 s). The code under test asks for its configured threads; a worker gives it one."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    os.environ["OMP_NUM_THREADS"] = "1"  # and the processes the tests start
    try:
        import torch
    except ImportError:  # the sim extra alone: nothing to pin
        return
    one_thread = torch.set_num_threads
    one_thread(1)
    torch.set_num_threads = lambda n: one_thread(1)  # noqa: ARG005


def make_teacher_zoo(zoo: Path, seed: int = 0, action: str = "rotors") -> Path:
    """Save a random TeacherPolicy in save_teacher's .pt format into ``zoo`` and export it to ONNX; its
    training world's ``action`` (what its outputs command) is ``action``."""
    import torch
    from skydodge.policies.export import export_policy
    from skydodge.policies.networks import TeacherPolicy
    from skydodge.simbridge.config import WorldConfig

    zoo.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    torch.save({"kind": "teacher", "state_dict": TeacherPolicy().state_dict(),
                "world": WorldConfig(action=action).model_dump(mode="json"), "train_config": {},
                "meta": {"note": "random init (tests)"}}, zoo / "teacher.pt")
    export_policy("teacher", zoo, zoo)
    return zoo


@pytest.fixture(scope="session")
def teacher_zoo(tmp_path_factory) -> Path:
    return make_teacher_zoo(tmp_path_factory.mktemp("zoo"))


@pytest.fixture(scope="session")
def ctbr_teacher_zoo(tmp_path_factory) -> Path:
    """A random teacher trained (so its files say) for the CTBR action: collective thrust + body rates."""
    return make_teacher_zoo(tmp_path_factory.mktemp("ctbr_zoo"), action="ctbr")

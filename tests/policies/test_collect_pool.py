"""Policy data's shares on a pool: the same arrays whether they render in this process or in two local workers
(on Ray: tests/tools/test_ray.py), and a share whose worker dies is rendered again, not lost or doubled."""

import numpy as np
import pytest
import torch
from skydodge.policies.detector import Detector
from skydodge.policies.pool import FAULT_ENV, PoolConfig
from skydodge.policies.vision import collect_parallel
from skydodge.simbridge.config import WorldConfig

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]
STEPS = 16


def make_detector(path):
    """A randomly initialised detector checkpoint (its embedding is what the data records)."""
    torch.manual_seed(0)
    torch.save({"kind": "detector", "state_dict": Detector().state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def detector_path(tmp_path_factory):
    return make_detector(tmp_path_factory.mktemp("det") / "detector.pt")


def _collect(tmp_path, name, teacher_zoo, detector_path, pool):
    out = tmp_path / f"{name}.npz"
    info = collect_parallel(WorldConfig(), 2, teacher_zoo / "teacher.pt", detector_path, STEPS, out, seed=7,
                            progress=False, store_frames=True, pool=pool)
    data = dict(np.load(out))
    frames = dict(np.load(out.with_suffix(".frames.npz")))
    return info, data, frames


def _same(a, b):
    assert a[0] == b[0]
    for got, want in ((a[1], b[1]), (a[2], b[2])):
        assert set(got) == set(want)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_shares_give_the_same_data_in_process_and_in_workers_that_die(tmp_path, teacher_zoo, detector_path,
                                                                       monkeypatch):
    in_process = _collect(tmp_path, "serial", teacher_zoo, detector_path, PoolConfig(workers=1))
    assert in_process[1]["state"].shape == (STEPS, 13) and in_process[0]["workers"] == 2
    monkeypatch.setenv(FAULT_ENV, "die:1")  # share 1's first worker dies: it is rendered again
    _same(_collect(tmp_path, "local", teacher_zoo, detector_path, None), in_process)
    assert not list(tmp_path.glob("*.part*"))

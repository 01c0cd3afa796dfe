"""`dataset policy` and `dataset detector` in shares (issue 34): --shares 2 gives the same arrays in this process
(--workers 1) and in two local workers (--workers 2, whose default is two shares; on a local Ray:
tests/tools/test_ray.py); without --shares the command writes the one stream of the library function called as
before shares existed; a detector share is the plain function on its seed, for either renderer."""

import numpy as np
import pytest
from click.testing import CliRunner
from skydodge.policies.datasets import collect_detector_frames, collect_policy_data, frames_path
from skydodge.policies.detector_data import load_frames
from skydodge.policies.networks import load_detector
from skydodge.policies.pool import PoolConfig
from skydodge.policies.teacher import load_teacher
from skydodge.policies.vision import collect_detector_parallel
from skydodge.simbridge.config import WorldConfig
from skydodge.tools.cli import main

from tests.helpers import json_tail
from tests.policies.test_collect_pool import make_detector

STEPS = 16
FRAMES = 12
SEED = 3


@pytest.fixture(scope="module")
def detector_path(tmp_path_factory):
    return make_detector(tmp_path_factory.mktemp("det") / "detector.pt")


def policy_data(out, teacher_zoo, detector, *extra: str) -> tuple[dict, dict, dict]:
    """`dataset policy` into ``out``: its printed info, its arrays and its stored frames' arrays."""
    r = CliRunner().invoke(main, ["dataset", "policy", "--steps", str(STEPS), "--out", str(out), "--seed", str(SEED),
                                  "--teacher", str(teacher_zoo / "teacher.pt"), "--detector", str(detector),
                                  "--store-frames", "--no-progress", *extra])
    assert r.exit_code == 0, r.output
    return json_tail(r.output), dict(np.load(out)), dict(np.load(frames_path(out)))


def detector_frames(out, teacher_zoo, *extra: str) -> tuple[dict, dict, list[str]]:
    """`dataset detector` into ``out``: its printed info, its frames as training reads them, its shard names."""
    r = CliRunner().invoke(main, ["dataset", "detector", "--frames", str(FRAMES), "--out", str(out), "--seed",
                                  str(SEED), "--teacher", str(teacher_zoo / "teacher.pt"), "--no-progress", *extra])
    assert r.exit_code == 0, r.output
    return json_tail(r.output), load_frames(out), sorted(p.name for p in out.glob("frames_*.npz"))


def same_arrays(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_help_names_the_shares():
    for cmd in ("policy", "detector"):
        r = CliRunner().invoke(main, ["dataset", cmd, "--help"])
        assert r.exit_code == 0 and "--shares" in r.output and "--ray" in r.output and "--task-timeout" in r.output
        assert "SEED*1000+i" in r.output and "Without --shares also the number of shares" in r.output


@pytest.mark.parametrize("extra", [["--workers", "1", "--shares", "0"], ["--shares", "2", "--workers", "0"]])
def test_bad_share_or_worker_counts_are_refused(extra, tmp_path):
    r = CliRunner().invoke(main, ["dataset", "policy", "--out", str(tmp_path / "p.npz"), *extra])
    assert r.exit_code == 2 and "is not in the range" in r.output


@pytest.mark.slow
@pytest.mark.multiprocess
def test_policy_shares_in_process_and_in_workers(tmp_path, teacher_zoo, detector_path):
    serial = policy_data(tmp_path / "serial.npz", teacher_zoo, detector_path, "--shares", "2", "--workers", "1")
    assert serial[0]["steps"] == STEPS and serial[0]["workers"] == 2 and serial[1]["state"].shape == (STEPS, 13)
    local = policy_data(tmp_path / "local.npz", teacher_zoo, detector_path, "--workers", "2")  # two shares
    assert local[0] == serial[0]
    same_arrays(local[1], serial[1])
    same_arrays(local[2], serial[2])
    assert not list(tmp_path.glob("*.part*"))
    # One share (no --shares, one worker): the library function's stream, the plain seed.
    one = policy_data(tmp_path / "one.npz", teacher_zoo, detector_path)
    teacher, _ = load_teacher(teacher_zoo / "teacher.pt")
    collect_policy_data(WorldConfig(), teacher, load_detector(detector_path), STEPS, tmp_path / "lib.npz", seed=SEED,
                        progress=False, store_frames=True)
    same_arrays(one[1], dict(np.load(tmp_path / "lib.npz")))
    same_arrays(one[2], dict(np.load(frames_path(tmp_path / "lib.npz"))))
    assert not np.array_equal(one[1]["state"], serial[1]["state"])  # two shares are other episodes



@pytest.mark.slow
@pytest.mark.multiprocess
def test_detector_shares_in_process_and_in_workers(tmp_path, teacher_zoo):
    serial = detector_frames(tmp_path / "serial", teacher_zoo, "--shares", "2", "--workers", "1")
    assert serial[0]["frames"] == FRAMES and serial[0]["shares"] == 2 and serial[0]["shards"] == 2
    assert serial[2] == ["frames_0000.npz", "frames_0001.npz"] and serial[1]["images"].shape[0] == FRAMES
    local = detector_frames(tmp_path / "local", teacher_zoo, "--workers", "2")  # two shares
    assert local[0] == serial[0] and local[2] == serial[2]
    same_arrays(local[1], serial[1])
    # One share: the library function's stream, the plain seed.
    one = detector_frames(tmp_path / "one", teacher_zoo)
    teacher, _ = load_teacher(teacher_zoo / "teacher.pt")
    info = collect_detector_frames(WorldConfig(), teacher, FRAMES, tmp_path / "lib", seed=SEED, progress=False)
    assert one[0] == info and "shares" not in info
    same_arrays(one[1], load_frames(tmp_path / "lib"))
    assert not np.array_equal(one[1]["images"], serial[1]["images"])


@pytest.mark.slow
def test_detector_shares_are_the_plain_function_on_their_seeds_with_the_batched_renderer(tmp_path, teacher_zoo):
    n = 17  # shares of 9 and 8 frames, shards of 4: 3 + 2 shards
    info = collect_detector_parallel(WorldConfig(), 2, teacher_zoo / "teacher.pt", n, tmp_path / "merged", seed=SEED,
                                     pool=PoolConfig(), progress=False, renderer="batched", shard_size=4)
    teacher, _ = load_teacher(teacher_zoo / "teacher.pt")
    parts = [collect_detector_frames(WorldConfig(), teacher, k, tmp_path / f"share{i}", seed=SEED * 1000 + i,
                                     progress=False, renderer="batched", shard_size=4) for i, k in enumerate((9, 8))]
    assert info["frames"] == n and info["shards"] == sum(p["shards"] for p in parts) == 5
    assert info["objects"] == {k: sum(p["objects"][k] for p in parts) for k in info["objects"]}
    names = sorted(p.name for p in (tmp_path / "merged").glob("frames_*.npz"))
    assert names == [f"frames_{i:04d}.npz" for i in range(5)]
    want = [load_frames(tmp_path / f"share{i}") for i in range(2)]
    same_arrays(load_frames(tmp_path / "merged"), {k: np.concatenate([w[k] for w in want]) for k in want[0]})

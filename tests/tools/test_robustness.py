"""bench robustness: one factor at a time, the same numbers whatever the number of workers."""

import json

import pytest
from click.testing import CliRunner
from skydodge.simbridge.config import WorldConfig
from skydodge.skywire.config import load_config
from skydodge.tools.cli import main
from skydodge.tools.robustness import factor_overrides

ARGS = ["bench", "robustness", "--policy", "scripted", "--around", "real", "--layouts", "1", "--seconds", "2",
        "--factor", "latency_ms=0,80", "--factor", "noise_scale=0", "--no-projectiles", "--json"]


def test_factors_set_the_real_profiles_fields():
    assert factor_overrides("latency_ms", 20.0) == ["realism.rotors.delay_s=0.02"]
    assert factor_overrides("motor_tau_scale", 2.0) == ["realism.rotors.tau_s=0.06"]
    assert all(o.endswith("=0.0") for o in factor_overrides("noise_scale", 0.0))


def test_noise_scale_scales_the_imus_and_the_state_estimates_noise_and_bias():
    real = WorldConfig(profile="real").realism
    for scale in (0.0, 2.0, 4.0):  # 4×: still within every field's bounds
        got = load_config(WorldConfig, None, ["profile=real", *factor_overrides("noise_scale", scale)]).realism
        for k, v in real.imu.model_dump().items():
            assert getattr(got.imu, k) == pytest.approx(scale * v), k
        for k in ("vel_noise_m_s", "vel_bias_sigma_m_s", "att_noise_rad", "att_bias_sigma_rad"):
            assert getattr(got.estimator, k) == pytest.approx(scale * getattr(real.estimator, k)), k
            assert getattr(real.estimator, k) > 0.0
        # not the estimate's delay, the camera or the actuators
        assert got.estimator.delay_s == real.estimator.delay_s
        assert got.camera == real.camera and got.rotors == real.rotors and got.airframe == real.airframe
    assert not load_config(WorldConfig, None, ["profile=real", *factor_overrides("noise_scale", 0.0)]
                           ).realism.imu.active
    assert factor_overrides("mass_offset_pct", -20.0) == ["realism.airframe.mass_offset=-0.2"]
    assert factor_overrides("camera_latency_ms", 83.0) == ["realism.camera.latency_s=0.083"]


def test_bench_robustness_sweeps_and_plots_alike_on_one_or_two_workers(tmp_path):
    serial = CliRunner().invoke(main, ARGS + ["--plot", str(tmp_path / "r.png")])
    assert serial.exit_code == 0, serial.output
    res = json.loads(serial.output[serial.output.index("{"):])
    points = res["factors"]["latency_ms"]["scripted"]
    assert [p["value"] for p in points] == [0.0, 80.0] and len(res["factors"]["noise_scale"]["scripted"]) == 1
    assert all(0.0 <= p["gates_passed_mean"] <= 5.0 and p["episodes"] >= 1 for p in points)
    assert (tmp_path / "r.png").stat().st_size > 5_000
    parallel = CliRunner().invoke(main, ARGS + ["--workers", "2"])
    assert parallel.exit_code == 0, parallel.output
    assert json.loads(parallel.output[parallel.output.index("{"):])["factors"] == res["factors"]


def test_an_unknown_factor_is_a_usage_error():
    r = CliRunner().invoke(main, ["bench", "robustness", "--policy", "scripted", "--factor", "wind=1"])
    assert r.exit_code == 2 and "unknown factor 'wind'" in r.output

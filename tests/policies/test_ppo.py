"""The batched PPO learner: GAE, SB3's networks and distribution, a tiny run's files, the CLI, bench train."""

import csv
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from skydodge.policies.ppo import ActorCritic, PPOConfig, gae, load_checkpoint, log_prob, model_for, train
from skydodge.policies.teacher import LOG_FIELDS, TrainConfig, load_teacher, make_ppo, phase_env
from skydodge.tools.cli import main

TINY = ["--set", "n_envs=8", "--set", "n_steps=16", "--set", "batch_size=64", "--set", "n_epochs=1", "--no-progress"]


def test_gae_matches_the_closed_form():
    # One env, 3 steps, the episode ends after step 1 (index 1): the sums stop there.
    g, lam = 0.9, 0.5
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5]])
    d = torch.tensor([[0.0], [1.0], [0.0]])
    last = torch.tensor([2.0])
    adv, ret = gae(r, v, d, last, g, lam)
    d2 = 3.0 + g * 2.0 - 1.5  # delta_2 bootstraps from last_values
    d1 = 2.0 - 1.0  # done: no bootstrap
    d0 = 1.0 + g * 1.0 - 0.5
    expected = [d0 + g * lam * d1, d1, d2]
    np.testing.assert_allclose(adv[:, 0].numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(ret.numpy(), (adv + v).numpy())
    # lambda = 1, no dones: advantages are discounted returns (bootstrapped) minus values, per env.
    rng = np.random.default_rng(0)
    r, v = torch.tensor(rng.normal(size=(5, 3)), dtype=torch.float32), torch.tensor(rng.normal(size=(5, 3)),
                                                                                    dtype=torch.float32)
    last = torch.tensor(rng.normal(size=3), dtype=torch.float32)
    adv, _ = gae(r, v, torch.zeros(5, 3), last, 0.95, 1.0)
    disc = [sum(0.95 ** (k - t) * r[k] for k in range(t, 5)) + 0.95 ** (5 - t) * last for t in range(5)]
    np.testing.assert_allclose(adv.numpy(), (torch.stack(disc) - v).numpy(), rtol=1e-5, atol=1e-5)


def test_the_actor_critic_is_sb3s_policy_with_its_distribution(tmp_path):
    cfg = TrainConfig(n_envs=4, n_steps=8, batch_size=32)
    sb3 = make_ppo(cfg, phase_env(cfg, 2, seed=0))
    sb3.save(tmp_path / "p.zip")
    ours = ActorCritic(cfg.log_std_init, cfg.use_sde)
    with torch.no_grad():
        ours.log_std.fill_(-1.0)
        sb3.policy.log_std.fill_(-1.0)  # saved before: the zip holds -2; check the load below
    load_checkpoint(tmp_path / "p.zip", ours)
    assert float(ours.log_std.detach().mean()) == pytest.approx(cfg.log_std_init)
    with torch.no_grad():
        sb3.policy.log_std.fill_(cfg.log_std_init)
    obs = torch.as_tensor(phase_env(cfg, 2, seed=1).reset())
    actions = torch.randn(obs.shape[0], 4) * 0.1
    with torch.no_grad():
        values, logp, ent = sb3.policy.evaluate_actions(obs, actions)
        latent, mean, value = ours(obs)
        std = ours.std(latent)
        np.testing.assert_allclose(value.numpy(), values.squeeze(-1).numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(log_prob(actions, mean, std).numpy(), logp.numpy(), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(mean.clamp(-1, 1).numpy(), sb3.predict(obs.numpy(), deterministic=True)[0],
                                   atol=1e-6)
    # SB3's initialisation: the action layer starts near zero (gain 0.01), the value layer does not.
    fresh = ActorCritic()
    assert fresh.action_net.weight.abs().max() < 0.05 < fresh.value_net.weight.abs().max()
    assert fresh.teacher.head.out is fresh.action_net


def test_a_tiny_run_writes_what_the_pipeline_reads(tmp_path):
    cfg = PPOConfig(n_envs=8, n_steps=16, batch_size=64, n_epochs=2, seed=5, learning_rate=(1e-3, 5e-4, 3e-4))
    summary = train(cfg, tmp_path, phases=(1, 2), steps=256, progress=False)
    for phase, lr in ((1, 1e-3), (2, 5e-4)):  # each phase ran at its own step size
        blob = torch.load(tmp_path / f"phase{phase}.pt", weights_only=True)
        assert blob["optimizer"]["param_groups"][0]["lr"] == pytest.approx(lr)
        # gSDE's log-std: phase 1 from log_std_init (-2), phase 2 from phase_log_std's -1.5, each moved a little
        start = {1: cfg.log_std_init, 2: cfg.phase_log_std[1]}[phase]
        assert float(blob["model"]["log_std"].mean()) == pytest.approx(start, abs=0.05)
    assert summary["phases"][2]["steps"] == 256 and summary["learner"] == "batched"
    assert json.loads((tmp_path / "summary.json").read_text())["phases"]["1"]["steps"] == 256
    assert (tmp_path / "curves.png").stat().st_size > 1000
    with (tmp_path / "log.csv").open() as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == LOG_FIELDS
    assert [(r["phase"], r["timesteps"]) for r in rows] == [("1", "128"), ("1", "256"), ("2", "128"), ("2", "256")]
    net, blob = load_teacher(tmp_path / "teacher.pt")
    assert blob["train_config"]["n_epochs"] == 2 and blob["meta"]["learner"] == "batched"
    trained = model_for(cfg)
    load_checkpoint(tmp_path / "phase2.pt", trained)
    obs = torch.as_tensor(phase_env(cfg, 2, seed=9).reset())
    with torch.no_grad():
        _, mean, _ = trained(obs)
        np.testing.assert_allclose(net(obs[:, :13], obs[:, 13:]).numpy(), mean.numpy(), atol=1e-6)
        torch.manual_seed(cfg.seed)
        untrained = model_for(cfg)  # the same initial weights: training moved them
        assert not torch.allclose(untrained(obs)[1], mean)


def test_train_teacher_learner_batched_resumes_from_its_phase_file(tmp_path):
    out = tmp_path / "t"
    r1 = CliRunner().invoke(main, ["train", "teacher", "--learner", "batched", "--out", str(out), "--phase", "1",
                                   "--steps", "128", *TINY])
    assert r1.exit_code == 0, r1.output
    assert (out / "phase1.pt").is_file() and not (out / "phase1.zip").exists()
    r2 = CliRunner().invoke(main, ["-v", "train", "teacher", "--learner", "batched", "--out", str(out), "--phase", "2",
                                   "--steps", "128", *TINY])
    assert r2.exit_code == 0, r2.output
    assert json.loads((out / "summary.json").read_text())["learner"] == "batched"
    # phase 2 started from phase 1's weights: its critic's first layer is phase 1's, moved by one update only
    p1, p2 = (torch.load(out / f"phase{k}.pt", weights_only=True)["model"] for k in (1, 2))
    key = "mlp_extractor.critic.1.weight"  # the critic's first layer (PPOConfig's critic)
    fresh = model_for(PPOConfig()).state_dict()[key]
    assert (p2[key] - p1[key]).abs().max() < (p2[key] - fresh).abs().max()
    bad = CliRunner().invoke(main, ["train", "teacher", "--learner", "batched", "--out", str(tmp_path / "b"), "--init",
                                    str(out / "teacher.pt"), "--steps", "128", *TINY])
    assert bad.exit_code != 0 and "not a batched-PPO checkpoint" in str(bad.exception)


def test_train_teacher_default_is_batched_and_sb3_stays_available(tmp_path):
    res = CliRunner().invoke(main, ["train", "teacher", "--out", str(tmp_path / "b"), "--phase", "1", "--steps", "128",
                                    *TINY])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["learner"] == "batched" and (tmp_path / "b" / "phase1.pt").is_file()
    out = tmp_path / "s"
    res = CliRunner().invoke(main, ["train", "teacher", "--learner", "sb3", "--out", str(out), "--phase", "1",
                                    "--steps", "128", *TINY])
    assert res.exit_code == 0, res.output
    assert (out / "phase1.zip").is_file() and not (out / "phase1.pt").exists()
    assert "learner" not in json.loads(res.output)  # the SB3 path's summary, unchanged
    net, _ = load_teacher(out / "teacher.pt")
    assert sum(p.numel() for p in net.parameters()) > 0


def test_bench_train_smoke():
    res = CliRunner().invoke(main, ["bench", "train", "--steps", "64", "--phase", "2", "--set", "n_envs=8",
                                    "--set", "n_steps=8", "--set", "batch_size=32", "--set", "n_epochs=1", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    for key in ("sb3_steps_per_s", "batched_steps_per_s", "ratio", "ratio_same_hparams", "cpu_cores"):
        assert key in data, key
    assert data["sb3_steps_per_s"] > 0 and data["batched_steps_per_s"] > 0
    assert data["ratio"] == pytest.approx(data["batched_steps_per_s"] / data["sb3_steps_per_s"], rel=0.01)
    assert data["sb3_steps"] == data["batched_steps"] == 64
    bad = CliRunner().invoke(main, ["bench", "train", "--set", "n_envs=0"])
    assert bad.exit_code == 2 and "n_envs" in bad.output


def test_reward_scaler_divides_by_the_std_of_the_discounted_return():
    from skydodge.policies.ppo import RewardScaler

    # A constant reward of 1 in episodes of 10 steps: the discounted return runs 1, 1 + g, ... and back to 0.
    gamma, n = 0.9, 64
    scaler = RewardScaler(n, gamma)
    done = np.zeros(n, dtype=bool)
    out = None
    returns = []
    ret = 0.0
    for t in range(400):
        done[:] = (t % 10) == 9
        out = scaler(np.ones(n), done)
        ret = ret * gamma + 1.0
        returns.append(ret)
        if done[0]:
            ret = 0.0
    expected = 1.0 / np.sqrt(np.var(returns))
    assert out.dtype == np.float32 and out.shape == (n,)
    assert out[0] == pytest.approx(expected, rel=0.02)


def test_adaptive_lr_moves_toward_the_desired_kl():
    from skydodge.policies.ppo import adapt_lr

    cfg = PPOConfig(lr_schedule="adaptive", desired_kl=0.01, lr_min=1e-4, lr_max=1e-3, learning_rate=5e-4)
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=cfg.learning_rate)
    adapt_lr(opt, 0.05, cfg)  # too far: shrink
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-4 / 1.5)
    adapt_lr(opt, 0.01, cfg)  # within [desired / 2, 2 desired]: keep
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-4 / 1.5)
    for _ in range(10):
        adapt_lr(opt, 0.001, cfg)  # too little: grow, up to lr_max
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3)


def test_the_critic_shape_is_a_config_field_and_an_sb3_zip_still_loads_the_actor(tmp_path):
    small = model_for(PPOConfig(critic_hidden=(64, 32), critic_activation="tanh"))
    assert isinstance(small.mlp_extractor.critic[-1], torch.nn.Tanh)
    obs = torch.as_tensor(phase_env(TrainConfig(n_envs=4), 2, seed=1).reset())
    assert small(obs)[2].shape == (4,)
    n_critic = sum(p.numel() for p in small.mlp_extractor.critic.parameters())
    assert n_critic == (33 * 64 + 64) + (64 * 32 + 32)
    cfg = TrainConfig(n_envs=4, n_steps=8, batch_size=32)
    sb3 = make_ppo(cfg, phase_env(cfg, 2, seed=0))
    sb3.save(tmp_path / "p.zip")
    load_checkpoint(tmp_path / "p.zip", small)  # the actor from SB3, the critic of another shape stays fresh
    with torch.no_grad():
        np.testing.assert_allclose(small(obs)[1].numpy(), sb3.policy.get_distribution(obs).distribution.mean.numpy(),
                                   atol=1e-6)


def test_train_teacher_profile_and_action_set_the_training_world(tmp_path):
    out = tmp_path / "r"
    res = CliRunner().invoke(main, ["train", "teacher", "--learner", "batched", "--out", str(out), "--phase", "1",
                                    "--steps", "128", "--profile", "real", "--action", "ctbr",
                                    "--set", "world.realism.rotors.tau_s=0.02", *TINY])
    assert res.exit_code == 0, res.output
    world = json.loads((out / "train_config.json").read_text())["world"]
    assert (world["profile"], world["action"]) == ("real", "ctbr")
    assert world["realism"]["rotors"]["tau_s"] == 0.02  # a --set wins over the profile
    assert world["realism"]["imu"]["gyro_noise_density"] > 0  # the rest is the real profile's
    bad = CliRunner().invoke(main, ["train", "teacher", "--out", str(tmp_path / "b"), "--profile", "mars"])
    assert bad.exit_code == 2 and "mars" in bad.output


def test_extrinsics_from_keeps_the_named_teachers_encoder_and_trains_the_head(tmp_path):
    """A CTBR head on the shipped teacher's frozen z encoder: mu is the shipped one bit for bit, the head moved."""
    from skydodge.companion.runtime import default_zoo

    shipped = default_zoo() / "teacher.pt"
    cfg = PPOConfig(n_envs=8, n_steps=16, batch_size=64, n_epochs=2, seed=3, extrinsics_from=str(shipped))
    cfg = cfg.model_copy(update={"world": cfg.world.model_copy(update={"action": "ctbr"})})
    train(cfg, tmp_path, phases=(1,), steps=256, progress=False)
    ref = torch.load(shipped, weights_only=True)["state_dict"]
    got = torch.load(tmp_path / "teacher.pt", weights_only=True)["state_dict"]
    for k, v in ref.items():
        if k.startswith("mu."):
            assert torch.equal(got[k], v), k
    torch.manual_seed(cfg.seed)
    head0 = model_for(cfg).teacher.head.state_dict()
    assert not torch.equal(got["head.features.0.weight"], head0["features.0.weight"])
    bad = PPOConfig(n_envs=8, n_steps=16, batch_size=64, extrinsics_from=str(tmp_path / "phase1.pt"))
    with pytest.raises(ValueError, match="not a teacher checkpoint"):
        train(bad, tmp_path / "b", phases=(1,), steps=128, progress=False)


def test_rehead_gives_the_ddm_a_head_trained_on_its_z_and_refuses_other_pairings(tmp_path):
    """The DDMP of another action space: the shipped DDM with a CTBR head trained on its teacher's frozen z."""
    from skydodge.companion.runtime import default_zoo
    from skydodge.policies.students import load_checkpoint as load_history_blob

    ddm_path = default_zoo() / "ddm.pt"
    ddm = load_history_blob(ddm_path)
    source = torch.load(default_zoo() / "teacher.pt", weights_only=True)  # a teacher with the DDM's head
    source["state_dict"].update({f"head.{k}": v for k, v in ddm["head_state_dict"].items()})
    torch.save(source, tmp_path / "source.pt")
    cfg = PPOConfig(n_envs=8, n_steps=16, batch_size=64, seed=2, extrinsics_from=str(tmp_path / "source.pt"))
    cfg = cfg.model_copy(update={"world": cfg.world.model_copy(update={"action": "ctbr"})})
    train(cfg, tmp_path / "ctbr", phases=(1,), steps=128, progress=False)
    new = torch.load(tmp_path / "ctbr" / "teacher.pt", weights_only=True)["state_dict"]
    res = CliRunner().invoke(main, ["train", "rehead", "--ddm", str(ddm_path), "--teacher",
                                    str(tmp_path / "ctbr" / "teacher.pt"), "--out", str(tmp_path / "ddm.pt")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["action"] == "ctbr"
    out = load_history_blob(tmp_path / "ddm.pt")
    assert out["world"]["action"] == "ctbr"
    assert all(torch.equal(v, new[f"head.{k}"]) for k, v in out["head_state_dict"].items())
    assert all(torch.equal(v, ddm["state_dict"][k]) for k, v in out["state_dict"].items())  # the DDM itself as it was
    # refused: a teacher not trained on another's z, and a source teacher whose head is not the DDM's
    plain = CliRunner().invoke(main, ["train", "rehead", "--ddm", str(ddm_path), "--teacher",
                                      str(default_zoo() / "teacher.pt"), "--out", str(tmp_path / "x.pt")])
    assert plain.exit_code == 2 and "extrinsics_from" in plain.output
    torch.save(torch.load(default_zoo() / "teacher.pt", weights_only=True), tmp_path / "source.pt")
    other = CliRunner().invoke(main, ["train", "rehead", "--ddm", str(ddm_path), "--teacher",
                                      str(tmp_path / "ctbr" / "teacher.pt"), "--out", str(tmp_path / "x.pt")])
    assert other.exit_code == 2 and "not trained through the head" in other.output

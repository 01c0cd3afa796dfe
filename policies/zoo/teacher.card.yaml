title: "teacher — privileged PPO policy (μ 20→256→128→8, head 21→128→64→32→16→4, GELU)"
summary: |
  The privileged teacher: reads the drone state s_t (13) and the SITL-only privileged vector (20:
  current gate's pose in the body frame, two projectile slots) and commands the four rotors at
  24 Hz. Trained with Stable-Baselines3 PPO on the batched numpy engine through the three-phase
  curriculum (hover, navigate, evade + navigate), each phase starting from the previous one's
  weights, with gSDE exploration on tanh(latent) and a perception-aware term that keeps the
  current gate in the forward camera's view (so vision students can imitate it).
commands:
  - "skydodge train teacher --out runs/teacher --seed 0    # all three phases, TrainConfig defaults"
  - "cp runs/teacher/teacher.pt policies/zoo/ && skydodge export --policy teacher --out policies/zoo"
data: "none: on-policy simulation, 4 M + 12 M + 24 M environment steps (1024 envs × 32 steps per update)"
wall_time: "31 min (1,857 s) on 2 CPU cores: phase 1 177 s, phase 2 550 s, phase 3 1,129 s (teacher_summary.json)"
facts:
  - "phases: 1 hover (4 M steps, γ 0.99), 2 navigate (12 M, γ 0.99, R_passed 100, R_crashed 5, λ_dist 10), 3 evade + navigate (24 M, γ 0.98, R_crashed 50, R_projectile 2)"
  - "curves: teacher_curves.png; per-rollout log: teacher_log.csv"
eval_command: |
  Measured with `skydodge eval --policy teacher --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine, 20 fixed layouts × 30 s; targets ≥ 4.5 gates / ≤ 1.5 s with projectiles, ≥ 4.9 / ≤ 1.4 s without;
  paper: 3.7 and 4.6 gates, 1.71 and 1.6 s).
evals:
  "with projectiles": teacher.eval.projectiles.json
  "without projectiles": teacher.eval.no_projectiles.json
reports:
  "Training summary (teacher_summary.json)": teacher_summary.json
notes: |
  Time to gate misses its targets (1.55 s with projectiles against ≤ 1.5 s, 1.50 s without against
  ≤ 1.4 s) while every episode passes all five gates. The policy flies stop-and-go: it accelerates
  to about 5 m/s between gates and brakes hard (pitch up to 60° nose-up) in the last metre, because
  the paper's privileged vector holds only the *current* gate, so the teacher cannot plan the turn
  to the next one before passing. What was tried: γ = 0.98 in phase 3 (faster: 1.50 / 1.46 s before
  the perception term), 24 M instead of 12 M phase-3 steps, and the perception term (gate in view
  63 % → 72 % of control steps, slightly slower). Giving the teacher the next gate's pose would be
  the direct fix; it changes the paper's 20-d privileged vector, so it is left for later.

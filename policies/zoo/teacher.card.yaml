title: "teacher — privileged PPO policy (μ 20→256→128→8, head 21→128→64→32→16→4, GELU)"
summary: |
  The privileged teacher: reads the drone state s_t (13) and the SITL-only privileged vector (20:
  current gate's pose in the body frame, two projectile slots) and commands the four rotors at
  24 Hz. Trained with Stable-Baselines3 PPO on the batched numpy engine through the three-phase
  curriculum (hover, navigate, evade + navigate), each phase starting from the previous one's
  weights, with gSDE exploration on tanh(latent) and a perception-aware term that keeps the
  current gate in the forward camera's view (so vision students can imitate it); then a short
  phase-3 fine-tune with a shorter horizon (γ 0.95) for speed between gates.
commands:
  - "skydodge train teacher --out runs/teacher --seed 0    # all three phases, TrainConfig defaults"
  - "skydodge train teacher --phase 3 --init runs/teacher/phase3.zip --set 'gamma=[0.99,0.99,0.95]' --steps 6000000 --out runs/teacher_fast95   # speed fine-tune"
  - "cp runs/teacher_fast95/teacher.pt policies/zoo/ && skydodge export --policy teacher --out policies/zoo"
data: "none: on-policy simulation, 4 M + 12 M + 24 M environment steps (1024 envs × 32 steps per update), then 6 M in the fine-tune"
wall_time: "31 min (1,857 s) on 2 CPU cores for the curriculum: phase 1 177 s, phase 2 550 s, phase 3 1,129 s (teacher_summary.json); the fine-tune 852 s (teacher_speed_summary.json), but it shared the cores with a test run for about 10 of those minutes: alone it runs at ≈ 23,000 steps/s, ≈ 4.5 min"
facts:
  - "phases: 1 hover (4 M steps, γ 0.99), 2 navigate (12 M, γ 0.99, R_passed 100, R_crashed 5, λ_dist 10), 3 evade + navigate (24 M, γ 0.98, R_crashed 50, R_projectile 2)"
  - "speed fine-tune: phase 3's rewards and settings, γ 0.98 → 0.95, 6 M steps from the curriculum's phase-3 weights; time to gate 1.55 / 1.50 s → 1.41 / 1.36 s, gates 5.00 / 5.00 → 4.97 / 5.00 (the same command with gamma=[0.99,0.99,0.96], scored with `skydodge eval --policy teacher --zoo DIR`, gave 1.44 / 1.42 s, 4.91 / 4.99 gates), gate in view 72 % → 71 %"
  - "the vision models (detector data, DDM, students) were trained with the curriculum teacher (runs/teacher/teacher.pt, before this fine-tune); the DDMP flies that teacher's head, which ships inside ddm.pt (ddm-head.onnx), so this fine-tune does not change the DDMP"
  - "over MAVLink (`skydodge fly --policy teacher --layouts 20 --seconds 30 [--no-projectiles] --json`): 4.91 / 5.00 gates, 1.40 / 1.36 s, real-time factor 10.9× / 10.1×"
  - "reproducible: the curriculum command rerun on a fresh checkout (2026-12-15, torch 2.13.0 CPU, 2,143 s) logged every one of its 1,223 rollout rows (teacher_log.csv) to the same digits, and its final head equals the head shipped inside ddm.pt bit for bit (max abs difference 0.0)"
  - "curves: teacher_curves.png (curriculum), teacher_speed_curves.png (fine-tune); per-rollout log: teacher_log.csv"
eval_command: |
  Measured with `skydodge eval --policy teacher --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine, 20 fixed layouts × 30 s; targets ≥ 4.5 gates / ≤ 1.5 s with projectiles, ≥ 4.9 / ≤ 1.4 s without;
  paper: 3.7 and 4.6 gates, 1.71 and 1.6 s).
evals:
  "with projectiles": teacher.eval.projectiles.json
  "without projectiles": teacher.eval.no_projectiles.json
reports:
  "Training summary (teacher_summary.json)": teacher_summary.json
  "Speed fine-tune summary (teacher_speed_summary.json)": teacher_speed_summary.json
notes: |
  Meets all four targets after the speed fine-tune: 4.97 / 5.00 gates (≥ 4.5 / ≥ 4.9) and 1.41 /
  1.36 s between gates (≤ 1.5 / ≤ 1.4). The curriculum alone flew stop-and-go (1.55 / 1.50 s):
  about 5 m/s between gates and a hard brake (pitch up to 60° nose-up) in the last metre, because
  the paper's privileged vector holds only the *current* gate. A shorter horizon makes the gate
  reward weigh more against the caution of the crash penalty: γ 0.98 (the curriculum's phase 3)
  → 0.96 → 0.95 gave 1.55 → 1.44 → 1.41 s with projectiles. Earlier tries: 24 M instead of 12 M
  phase-3 steps, the perception term (gate in view 63 % → 72 %, slightly slower), a smooth-action
  fine-tune (no change). Giving the teacher the next gate's pose would let it plan the turn; it
  changes the paper's 20-d privileged vector and was not needed.

title: 'v1/ddm — shipped until 2026-12-17 (now the source the shipped ddm is distilled from): Drone Dynamics Module (4-layer Transformer on 12 steps of [s_t ⊕ embedding] → ẑ ∈ R^8, distilled from a 6-layer soup); DDMP = teacher head on (s_t, ẑ)'
summary: |
  The Drone Dynamics Module reads the last k = 12 control steps (0.5 s at 24 Hz) of the drone state
  s_t (13) and the frozen detector's 128-d frame embedding, and predicts the teacher's privileged
  latent z_t. The DDMP flies the teacher's frozen policy head on (s_t, ẑ_t): camera and IMU only.
  The teacher is the curriculum teacher (runs/teacher/teacher.pt, before the shipped teacher's
  speed fine-tune); its head ships inside ddm.pt and is exported as ddm-head.onnx.
  The runtimes fly detector, DDM and head as one graph, ddmp-pipeline.onnx (`skydodge export
  --policy ddmp`; int8: ddmp-pipeline.int8.onnx, the same MatMuls quantised as in ddm.int8.onnx).
  It flies the very episodes the three graphs flew: all four eval JSONs of the DDMP here came out
  the same to the last digit when rerun on it (2026-12-16).
  Trained by MSE to z_t on teacher unrolls, then DAgger rounds in which the DDMP flies and the
  teacher labels the states it visits.
  The shipped weights are a soup of a soup (`skydodge train soup`, the element-wise mean of the
  weights): first the mean of three fine-tunes of one DDM (ddm_ft2), runs/vision/ddm_soup.pt;
  then that soup flew one more DAgger round and the shipped DDM averages it with two fine-tunes of
  it: one on that round, one on that round plus the steps flown by the second soup and by the
  student Transformer (student-transformer.md).
  The shipped DDM is a distillate of that 6-layer soup (runs/vision3/soup_1c.pt, the DDM shipped
  until git e001a13): 4 encoder layers instead of 6, started from the soup's blocks 0, 2, 3 and 5
  (`--set distill_init=blocks`), trained on the soup's own ẑ (through its head) on the 900,000 steps
  flown by the soups, the student Transformer and a 3-layer distillate (`--distill-from`). It flies
  as the soup did at two thirds of its weights (DDM graph ≈ 0.25 against ≈ 0.37 ms alone).
commands:
- 'skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt   # frames, detector, data, DDM, DAgger, students'
- 'skydodge train ddm --init runs/vision/ddm_round7.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --epochs 3 --set lr=5e-4 --teacher runs/teacher/teacher.pt --out runs/vision/ddm_ft.pt   #
  fine-tune on all rounds'
- 'skydodge train ddm --init runs/vision/ddm_ft.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --epochs 9 --set lr=5e-4 --teacher runs/teacher/teacher.pt --out runs/vision/ddm_ft2.pt   #
  longer fine-tune (lr halves every 3 epochs)'
- 'skydodge train dagger --ddm runs/vision/ddm_ft2.pt --teacher runs/teacher/teacher.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --set rounds=3 --out runs/dagger   #
  3 gentle DAgger rounds (lr 6.25e-5, 2 epochs)'
- 'skydodge train dagger --ddm runs/vision/ddm_ft2.pt --teacher runs/teacher/teacher.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --set rounds=2 --set lr=2.5e-4 --set
  epochs=3 --out runs/dagger_lr25e-5_try   # a branch at lr 2.5e-4; its round-2 data are kept'
- 'skydodge train dagger --ddm runs/vision/ddm_ft2.pt --teacher runs/teacher/teacher.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data
  runs/dagger/policy_2.npz --data runs/dagger/policy_3.npz --data runs/dagger_lr25e-5_try/policy_2.npz --set rounds=1 --set steps=300000 --set epochs=6 --set lr=2.5e-4 --set seed=300 --out runs/dagger_big   #
  300,000 steps flown by ddm_ft2, then 6 epochs on all 710,000'
- skydodge train ddm --init runs/vision/ddm_ft2.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data runs/dagger/policy_2.npz --data
  runs/dagger/policy_3.npz --epochs 3 --set lr=1.25e-4 --set action_weight=3 --teacher runs/teacher/teacher.pt --out runs/vision/ddm_ft3.pt
- skydodge train ddm --init runs/vision/ddm_ft2.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data runs/dagger/policy_2.npz --data
  runs/dagger/policy_3.npz --data runs/dagger_lr25e-5_try/policy_2.npz --data runs/dagger_big/policy_1.npz --epochs 3 --set lr=1.25e-4 --set action_weight=3 --set seed=1 --teacher runs/teacher/teacher.pt
  --out runs/vision/ddm_ft4.pt
- skydodge train soup runs/vision/ddm_ft3.pt runs/dagger_big/ddm_1.pt runs/vision/ddm_ft4.pt --out runs/vision/ddm_soup.pt
- 'skydodge train dagger --ddm runs/vision/ddm_soup.pt --teacher runs/teacher/teacher.pt --set rounds=1 --set steps=300000 --set epochs=3 --set lr=1.25e-4 --set seed=600 --out runs/dagger_soup   #
  the first soup flies 300,000 steps; 3 epochs from it on those steps alone'
- skydodge train soup runs/vision/ddm_soup.pt runs/dagger_soup/ddm_1.pt --out runs/vision2/ddm_soup2.pt
- 'skydodge train dagger --ddm runs/vision2/ddm_soup2.pt --teacher runs/teacher/teacher.pt --data runs/dagger_soup/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=700 --out runs/dagger_soup2   # the second soup flies 150,000 steps (only its data are used)'
- 'skydodge train dagger --student runs/student2/dagger/ddm_1.pt --teacher runs/teacher/teacher.pt --data runs/dagger_soup/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=800 --out runs/student3   # the student flies 150,000 steps (student-transformer.md)'
- skydodge train ddm --init runs/vision/ddm_soup.pt --data runs/dagger_soup/policy_1.npz --data runs/dagger_soup2/policy_1.npz --data runs/student3/policy_1.npz --epochs 3 --set lr=1.25e-4 --teacher runs/teacher/teacher.pt --out runs/vision3/ddm_c.pt
- skydodge train soup runs/vision/ddm_soup.pt runs/dagger_soup/ddm_1.pt runs/vision3/ddm_c.pt --out runs/vision3/soup_1c.pt
- 'skydodge train ddm --distill-from runs/vision3/soup_1c.pt --data runs/dagger_soup/policy_1.npz --data runs/dagger_soup2/policy_1.npz --data runs/student3/policy_1.npz --data runs/student4/policy_1.npz --epochs 6 --set layers=3 --set lr=5e-4 --set action_weight=3 --out runs/distill/ddm_l3.pt   # a 3-layer distillate of the soup from scratch: it flies the round below'
- 'skydodge train dagger --ddm runs/distill/ddm_l3.pt --teacher runs/teacher/teacher.pt --data runs/dagger_soup/policy_1.npz --data runs/dagger_soup2/policy_1.npz --data runs/student3/policy_1.npz --data runs/student4/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=2.5e-4 --set action_weight=3 --set distill_from=runs/vision3/soup_1c.pt --set seed=900 --out runs/distill/dagger_l3   # 150,000 steps flown by the 3-layer DDMP (only its data are used)'
- 'skydodge train ddm --distill-from runs/vision3/soup_1c.pt --data runs/dagger_soup/policy_1.npz --data runs/dagger_soup2/policy_1.npz --data runs/student3/policy_1.npz --data runs/student4/policy_1.npz --data runs/distill/dagger_l3/policy_1.npz --epochs 6 --set layers=4 --set distill_init=blocks --set lr=3e-4 --set action_weight=3 --out runs/distill/ddm_l4b.pt   # the shipped DDM: 4 layers from the soup''s blocks 0, 2, 3, 5'
- cp runs/distill/ddm_l4b.pt policies/zoo/ddm.pt && cp runs/vision/detector.pt policies/zoo/ && skydodge export --policy ddmp --out policies/zoo
- "mkdir -p policies/zoo/v1 && cp policies/zoo/ddm.pt policies/zoo/v1/ddm.pt   # 2026-12-17: kept as the source of the vision chain on the ranked detector (../ddm.md)"
data: '710,000 control steps: 80,000 with the teacher flying (439 episodes, 4.96 gates each), then 7 DAgger rounds × 30,000 steps with the DDMP flying and the teacher labelling (teacher-action probability
  0.5, 0.25, 0.1, 0, 0, 0, 0; the DDMP''s own episodes passed 0.21, 0.31, 0.27, 1.59, 0.84, 1.07, 0.69 gates): the 290,000 steps ddm_ft2 was trained on; then 4 DAgger rounds × 30,000 flown by ddm_ft2 and
  its fine-tunes (2.75, 2.73, 2.44, 1.67 gates per episode) and one of 300,000 flown by ddm_ft2 (2,383 episodes, 2.87 gates each); then 300,000 more flown by the first soup (2,078 episodes, 3.57 gates each; runs/dagger_soup/policy_1.json), the only data of the fine-tune runs/dagger_soup/ddm_1.pt; the last fine-tune (runs/vision3/ddm_c.pt) trains on those plus 150,000 flown by the second soup (959 episodes, 3.92 gates each) and 150,000 flown by the student Transformer (1,053 episodes, 3.24 gates each), 600,000 in all; the shipped distillate: 900,000 steps, those flown by the first and second soups and by the student Transformer''s second and third rounds (runs/dagger_soup, dagger_soup2, student3, student4; 750,000) and 150,000 flown by the 3-layer distillate (runs/distill/dagger_l3: 1,055 episodes, 3.44 gates each), its targets the soup''s own ẑ on each history; 5 % of episodes held out'
wall_time: 'DDM ≈ 2.7 h in all on 2 CPU cores (round 0: 10 epochs, 494 s; rounds 1-7: 2 epochs each, 114-259 s; ddm_ft 498 s; ddm_ft2 1,505 s; ddm_ft3 502 s; runs/dagger_big 2,110 s of training after 21
  min of rendering; ddm_ft4 987 s; the soups: seconds; the DAgger round of the first soup ≈ 25 min of rendering + 478 s of training; the rounds flown by the second soup and the student ≈ 18 and 15 min of rendering; ddm_c 1,129 s); data rendering ≈ 21 min for the first 290,000 steps, ≈ 35 min for the 420,000 more, with 2 worker processes; whole pipeline ≈ 5 h on 2 CPU cores,
  partly shared with other jobs; then the distillation: ddm_l3 1,069 s, its DAgger round 9.6 min of rendering (file times), ddm_l4b 1,780 s'
facts:
- AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every third of the epochs, batch 512; loss = MSE(ẑ, z) + 1.0 · MSE(clip(head(s, ẑ)), clip(head(s, z)))
- 'fine-tunes on all 290,000 steps after the last DAgger round: 3 epochs from lr 5e-4 halving every epoch (validation z MSE 0.084 → 0.077; DDMP 1.35 / 1.20 → 1.86 / 1.58 gates), then 9 epochs from lr 5e-4
  halving every 3 (ddm_ft2: validation z MSE 0.074, action-space MSE 0.051; DDMP 2.73 / 2.94 gates)'
- 'soup ingredients (validation sets differ with the data): ddm_ft2; ddm_ft3 (val z MSE 0.056, action 0.033 on its 380,000 steps; 3.02 / 2.64 gates alone); runs/dagger_big/ddm_1 (val z MSE 0.085, action
  0.045 on 710,000 steps; 2.97 / 2.46 alone); ddm_ft4 (val z MSE 0.081, action 0.040); ddm.report.json lists each one''s training summary'
- 'choosing the soup on held-out layouts (with / without projectiles; seeds 1000-1019, then 2000-2019): ddm_ft2 alone 2.92 / 2.57; ddm_ft2 + ddm_ft3 + dagger_big 3.55 / 3.11, 3.23 / 3.40; + ddm_ft4 3.30
  / 3.55, 3.40 / 3.29; ddm_ft3 + dagger_big + ddm_ft4 (shipped) 3.70 / 3.40, 3.71 / 3.33; ddm_ft2 + ddm_ft3 + dagger_big + the two gentle DAgger DDMs 3.08 / 2.91 (first set only)'
- 'choosing the second soup (same held-out seeds): the first soup 3.70 / 3.40, 3.71 / 3.33; its fine-tune on the 300,000 steps it flew (runs/dagger_soup/ddm_1.pt: val z MSE 0.065, action 0.038) alone 3.83 / 3.48 (first set only); the two averaged (the second soup) 4.06 / 3.66, 3.69 / 3.58; with a third ingredient (the same fine-tune with a 3× action-space loss and seed 7, runs/vision2/ddm_aw3.pt) 3.66 / 3.45, 4.01 / 3.39; the round flown by the second soup (runs/dagger_soup2: its own flights 3.92 gates per episode; its fine-tune from the second soup, 3 epochs on 450,000) averaged with the second soup 3.37 / 3.39, 3.34 / 3.32 (missed gates 32-41 of about 100 episodes): not kept'
- 'choosing the third soup (same held-out seeds): ddm_c (from the first soup, 3 epochs on the 600,000 steps flown by the first soup, the second soup and the student; val z MSE 0.049, action 0.029) averaged with the first soup 3.92 / 3.87, 3.84 / 3.63; the first soup, runs/dagger_soup/ddm_1.pt and ddm_c averaged (shipped) 4.19 / 3.83, 3.92 / 3.70, above the second soup on all four; not switched to, being within the noise of it: the same soup with ddm_d instead of ddm_c (`skydodge train ddm` as for ddm_c with --data runs/student4/policy_1.npz added, the 150,000 steps of the student''s third round, student-transformer.md; 750,000 steps, 1,469 s) 4.24 / 3.96, 4.00 / 3.70, and with both 4.18 / 4.01, 3.72 / 3.48'
- 'the held-out scores come from the same commands as the shipped ones, on a copy of the zoo: `skydodge train soup A.pt B.pt … --out Z/ddm.pt && skydodge export --policy ddmp --zoo Z --out Z && skydodge
  eval --policy ddmp --runtime onnx --zoo Z --seed-base 1000 [--no-projectiles] --json` (Z a copy of policies/zoo; seed base 2000 for the second set)'
- 'run to run spread: the same weights on the torch runtime score 3.54 / 3.30 gates (success 53 % / 46 %): the closed loop amplifies float differences of 1e-7, so differences below ≈ 0.4 gates on these
  20 layouts are noise'
- 'distillation (the shipped DDM): its targets are the soup''s ẑ on each history and, 3× weighted, the soup''s head''s action on (s, ẑ); it starts from the soup''s weights with blocks 0, 2, 3 and 5 of its six (`--set distill_init=blocks`); 6 epochs from lr 3e-4 halving every 2; validation ẑ MSE to the soup 0.0052, action 0.0034 (ddm.report.json)'
- 'choosing the distillate on held-out layouts (seeds 1000-1019 | 2000-2019, with / without projectiles; the soup: 4.19 / 3.83 | 3.92 / 3.70): 3 layers from scratch (ddm_l3) 3.33 / 2.96 | 3.38 / 3.09 (gate-frame crashes 37 / 46 of about 110 episodes); 3 layers from blocks 0, 2, 5 on the 750,000 steps (runs/distill/ddm_l3b.pt, lr 3e-4) 4.28 / 3.66 | 3.78 / 3.17, and 3.89 / 3.75 on the protocol (the target without projectiles is ≥ 4.0): not shipped; 4 layers from blocks 0, 2, 3, 5 on the 900,000 (shipped) 4.16 / 3.86 | 3.54 / 3.78, a mean of 3.84 against the soup''s 3.91: within the noise; 3 layers from blocks 0, 2, 5 on the same 900,000 (runs/distill/ddm_l3c.pt, 1,518 s, validation ẑ MSE 0.0064 against the 4 layers'' 0.0052) 4.17 / 3.61 | 3.31 / 3.31: not kept'
- 'speed (`skydodge bench sitl --json`, four runs each, alternated with a copy of the zoo holding the soup, on 2026-12-15, a slow day for the VM): DDM graph alone (`graph_ms_onnx`) 0.24-0.28 ms against 0.37-0.59 ms at the median; onnx tick p50 1.69, 1.44, 1.84, 1.65 ms (median 1.67) against 2.06, 1.88, 1.59, 2.12 (1.97); p99 2.81, 2.14, 2.75, 3.08 (2.78) against 3.18, 2.90, 2.55, 3.84 (3.04); the DDM stage in flight 0.58, 0.45, 0.60, 0.53 ms against 0.83, 0.81, 0.63, 0.85 at the median'
eval_command: |
  Measured with `skydodge eval --policy ddmp --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; targets ≥ 3.5 gates with projectiles, ≥ 4.0 without,
  time to gate ≤ 1.6 s; paper: 1.3 and 1.3 gates).
evals:
  with projectiles: ddmp.eval.projectiles.json
  without projectiles: ddmp.eval.no_projectiles.json
  int8 DDM (--runtime onnx-int8), with projectiles: ddmp.int8.eval.projectiles.json
  int8 DDM (--runtime onnx-int8), without projectiles: ddmp.int8.eval.no_projectiles.json
reports:
  The distillation (ddm.report.json): ddm.report.json
  The 6-layer soup it learned from and its ingredients (ddm-soup.report.json): ddm-soup.report.json
notes: |
  Meets ≥ 3.5 gates with projectiles (4.26), ≥ 4.0 without (4.36) and time to gate ≤ 1.6 s
  (1.55 / 1.51 s), flying the onboard detector distilled from the one it was trained on (detector.md;
  on that one, detector-source, it flew 4.06 / 4.16, 1.54 / 1.51 s). It flies 3.3–3.4× the paper's
  DDMP (1.3 / 1.3 gates). The 6-layer soup it was
  distilled from flew 4.05 / 4.04 (1.53 / 1.50 s): the distillate is as good within the noise, with
  a DDM graph a third faster (facts above). What follows up to the int8 graph is the soup's story.
  The first soup flew 3.58 / 3.35; one DAgger round flown by it and the average of it with its
  fine-tune on that round (the second soup) brought 3.80 / 3.85, with fewer tilt crashes (33 → 8 of
  the episodes with projectiles) and more missed gates (5 → 21): missing a gate became the first
  failure. The third ingredient, fine-tuned on that round plus the steps flown by the second soup and
  by the student Transformer, brought 4.05 / 4.04
  (missed gates 19 / 17 of 100 / 107 episodes, gate frames 5 / 10, tilt 7 / 5; success 69 % / 70 %). The teacher it imitates flies bang-bang (rotor commands jump
  between the limits from step to step), and the DDMP's errors compound: after round 0 (z MSE 0.02
  on the teacher's own states) its flights with the teacher's action on half the steps lasted 41
  steps (1.7 s) on average (runs/vision/policy_round1.json); DAgger brought its own flights to about
  1 gate. What lifted it: training longer at a higher learning rate on the aggregated data (1.35 →
  1.86 → 2.73 gates with projectiles), then averaging the weights of fine-tunes that alone were no
  better than their parent (2.73 → 3.58). More DAgger rounds on their own did not help: the DDMP's
  own flights went 2.75 → 1.67 gates per episode at lr 2.5e-4 (3 epochs per round) and 2.73 → 2.44
  at lr 6.25e-5 (2 epochs), runs/dagger*/policy_*.json; their data are in the soup's fine-tunes.
  Also tried: a low-pass filter on ẑ (α = 0.6): 1.00 / 0.50 gates, the head needs ẑ without lag;
  an int8 graph of the whole DDM (input projection included: z error against the teacher 0.022 →
  0.041 on training states). Crashes of the first soup (with projectiles, 111 episodes): tilt 33, gate frames 10,
  missed gates 5, projectile 1; success 62. Of the second soup (101 / 104 episodes with / without
  projectiles): missed gates 21 / 25, tilt 8 / 12, gate frames 6 / 3, projectile 2 / 0; success 64 / 64.
  A fourth ingredient, not kept: 3 epochs from the soup on the 710,000 steps plus the student
  Transformer's 100,000 DAgger steps and the 100,000 of its second round (`skydodge train ddm --init
  runs/vision/ddm_soup.pt <the 13 datasets> --data runs/student2/dagger/policy_1.npz --data
  runs/student2/dagger2/policy_1.npz --epochs 3 --set lr=1.25e-4 --set action_weight=3 --set seed=2
  --out runs/vision/ddm_ft5.pt`, 1,586 s). Held-out seeds 1000-1019 | 2000-2019, with / without
  projectiles: alone 3.52 / 3.69 | 3.29 / 3.17, in a soup of four 3.83 / 3.39 | 3.48 / 3.47, against
  the shipped soup's 3.70 / 3.40 | 3.71 / 3.33: the same within the noise.
  The int8 graph `ddm.int8.onnx` (`--runtime onnx-int8`; written by `skydodge export --policy ddmp`,
  its card `ddm.int8.card.md`) has int8 weights per output channel in every MatMul but the input
  projection, which stays float (quantised with one activation scale for the state and the embedding
  together, it doubled the z error). Its z differs from the float graph's by MSE 7e-5 on 2,764
  states the DDMP flew (measured on the soup; the DDM's own error against the teacher's z there:
  0.044). The distillate's int8 graph (7-bit weights since 2026-12-16: README, Benchmarks) flies 4.33 /
  4.41 gates on the protocol with the onboard detector (the float graph 4.26 / 4.36); with 8-bit
  weights and detector-source it had flown 4.05 / 4.29 on an earlier machine, and 1.81 / 1.56 on this
  one, whose CPU (no VNNI) saturates onnxruntime's 8-bit products. The soup's flew 4.02 / 3.87 on the protocol; over eight sets of 20 layouts (seeds 0, 1000, 2000 with and without
  projectiles; 3000, 4000 with, by hand with `eval --seed-base B`) a mean of 3.90 against 4.01 for
  the float graph, per set −0.59 to +0.24: within the noise. Up to ≈ 0.12 ms off the median tick (README, Benchmarks).

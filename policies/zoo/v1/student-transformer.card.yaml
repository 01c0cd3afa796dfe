title: "v1/student-transformer — shipped until 2026-12-17 (now the source the shipped student-transformer is distilled from): vision student (transformer on 12 steps of [s_t ⊕ embedding], mean-pooled, MLP head → 4 rotor commands)"
summary: |
  The runtimes fly it with the detector as one graph, student-transformer-pipeline.onnx (int8: student-transformer-pipeline.int8.onnx)
  (`skydodge export --policy student-transformer`), which flies the very episodes the two graphs flew (its
  eval JSONs here came out the same to the last digit when rerun on it, 2026-12-16).
  Imitates the teacher's action directly from the last k = 12 control steps of the drone state and
  the frozen detector's 128-d frame embedding (camera and IMU only). Trained by MSE to the
  teacher's action (no teacher head at run time: the network outputs the rotor commands).
  Its encoder starts from the shipped DDM's (`--init-encoder`: the scaling and the 6 Transformer
  layers that already read the embedding history; the MLP head starts fresh), then 3 epochs on all
  710,000 labelled steps, then two DAgger rounds in which this student flies and the teacher labels;
  the second one trains on its own 150,000 steps together with the 300,000 steps the DDMP's first
  soup flew (ddm.md), which is what lifted it from 3.31 / 2.89 to 4.20 / 4.47 gates.
commands:
  - "skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt   # data, detector; see ddm.md for the DDM and its soup"
  - |
    skydodge train student --arch transformer --init-encoder runs/vision/ddm_soup.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data runs/dagger/policy_2.npz --data runs/dagger/policy_3.npz --data runs/dagger_lr25e-5_try/policy_2.npz --data runs/dagger_big/policy_1.npz --epochs 3 --set lr=1.25e-4 --out runs/student2/st_enc.pt
  - |
    skydodge train dagger --student runs/student2/st_enc.pt --teacher runs/teacher/teacher.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data runs/dagger/policy_2.npz --data runs/dagger/policy_3.npz --data runs/dagger_lr25e-5_try/policy_2.npz --data runs/dagger_big/policy_1.npz --set rounds=1 --set steps=100000 --set epochs=3 --set lr=1.25e-4 --set seed=500 --out runs/student2/dagger
  - |
    skydodge train dagger --student runs/student2/dagger/ddm_1.pt --teacher runs/teacher/teacher.pt --data runs/dagger_soup/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=800 --out runs/student3   # the second round; runs/dagger_soup/policy_1.npz: ddm.md
  - "cp runs/student3/ddm_1.pt policies/zoo/student-transformer.pt && skydodge export --policy student-transformer --out policies/zoo"
  - "mkdir -p policies/zoo/v1 && cp policies/zoo/student-transformer.pt policies/zoo/v1/student-transformer.pt   # 2026-12-17: kept as the source of the vision chain on the ranked detector (../ddm.md)"
data: "first round: the DDM's 710,000 steps (ddm.md) plus 100,000 steps flown by st_enc itself (787 episodes, 2.72 gates each); second round (shipped): 150,000 steps flown by the first-round student (1,053 episodes, 3.24 gates each; runs/student3/policy_1.json) plus the 300,000 steps flown by the DDMP's first soup (2,078 episodes, 3.57 gates each; ddm.md), every step labelled by the curriculum teacher; 5 % of episodes held out"
wall_time: "1,161 s (st_enc, 3 epochs on 710,000 steps) + ≈ 7 min rendering the first DAgger round with 2 worker processes + 1,111 s (3 epochs on 810,000 steps) + 14.5 min rendering the second round + 643 s (3 epochs on 450,000 steps) on 2 CPU cores, after the shared data, detector and DDM"
facts:
  - "AdamW lr 1.25e-4, weight decay 1e-2, lr ×0.5 every epoch (a third of 3 epochs), batch 512"
  - "validation action MSE 0.040 (st_enc) → 0.036 after the first DAgger round → 0.032 after the second (on its own data; student-transformer.report.json); the pipeline's student from scratch: 0.080"
eval_command: |
  Measured with `skydodge eval --policy student-transformer --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
  Chosen on held-out layouts (`--seed-base 1000` and `2000`, with / without projectiles), not on these.
evals:
  "with projectiles": student-transformer.eval.projectiles.json
  "without projectiles": student-transformer.eval.no_projectiles.json
  "int8 (--runtime onnx-int8), with projectiles": student-transformer.int8.eval.projectiles.json
  "int8 (--runtime onnx-int8), without projectiles": student-transformer.int8.eval.no_projectiles.json
reports:
  "Training report (student-transformer.report.json)": student-transformer.report.json
notes: |
  4.30 / 4.67 gates per episode with / without projectiles on the onboard detector (4.20 / 4.47 on
  detector-source, the one it was trained on; paper 1.1 / 1.3; target ≥ 3.0 met in both;
  the first-round student flew 3.31 / 2.89). The pipeline's student trained from scratch on 290,000
  steps flew 0.85 / 0.84.
  Held-out layouts, with / without projectiles, seeds 1000–1019 | 2000–2019: st_enc (the DDM's encoder,
  3 epochs) 2.73 / 2.72 | –; after its DAgger round 3.35 / 2.50 | 3.07 / 2.77; its second round on its own
  150,000 steps plus the first soup's 300,000 (shipped) 3.94 / 4.00 | 3.66 / 3.81, and that averaged with
  the first-round student (`skydodge train soup`) 3.77 / 3.44 | 4.09 / 3.70 (not kept: lower without
  projectiles). An earlier second round (`--student runs/student2/dagger/ddm_1.pt` with the older
  data, +100,000 steps flown by the student at 3.15 gates each, 2 epochs) lost gates (2.90 / 2.26 | 2.98 / 2.23; more missed gates), and so did
  soups of st_enc and the first-round student (2.93 / 2.71 | –; 2.91 / 2.57 | 2.92 / 2.30). What the
  second round that helped had is fresh data the better DDMP flew and no old rounds in its mix.
  A third round, not kept: `skydodge train dagger --student runs/student3/ddm_1.pt --teacher
  runs/teacher/teacher.pt --data runs/dagger_soup2/policy_1.npz --set rounds=1 --set steps=150000
  --set epochs=3 --set lr=1.25e-4 --set seed=900 --out runs/student4` (its own flights 4.18 gates per
  episode, 3 epochs on those and the 150,000 steps the second DDM soup flew, 780 s): 2.53 / 2.06 |
  3.39 / 2.73, with many more gate-frame crashes and missed gates; as with the DDM, the round after a
  good one lost gates.
  Tried earlier and not kept: the DDM's recipe of a longer fine-tune at a higher lr from the scratch
  student (`--init runs/vision/student-transformer.pt <rounds 0-7> --epochs 6 --set lr=5e-4`): validation
  MSE 0.080 → 0.056 but 0.90 / 0.59 gates. What made the difference is the DDM's encoder as the start:
  it was trained (through the teacher's head) to extract the teacher's latent from the history.
  The int8 graph `student-transformer.int8.onnx` (`--runtime onnx-int8`, written by `skydodge export
  --policy student-transformer`, card `student-transformer.int8.card.md`; the DDM's recipe: int8
  weights per output channel, input projection kept float): action MSE 1.6e-4 against the float
  graph on 2,762 states it flew (runs/student3; by hand), 0.26 ms alone against 0.36–0.39 ms (by hand), and 4.15 / 4.21
  gates on the protocol with 7-bit weights (since 2026-12-16, README) and the onboard detector (float
  4.30 / 4.67); with 8-bit weights and detector-source it had flown 4.26 / 4.61 on an earlier machine,
  1.81 / 1.70 on this one (no VNNI: saturated int8 products).

title: "student-transformer — vision student (transformer on 12 steps of [s_t ⊕ embedding], mean-pooled, MLP head → 4 rotor commands)"
summary: |
  Imitates the teacher's action directly from the last k = 12 control steps of the drone state and
  the frozen detector's 128-d frame embedding (camera and IMU only). Trained by MSE to the
  teacher's action (no teacher head at run time: the network outputs the rotor commands).
  Its encoder starts from the shipped DDM's (`--init-encoder`: the scaling and the 6 Transformer
  layers that already read the embedding history; the MLP head starts fresh), then 3 epochs on all
  710,000 labelled steps, then one DAgger round in which this student flies and the teacher labels.
commands:
  - "skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt   # data, detector; see ddm.md for the DDM and its soup"
  - |
    skydodge train student --arch transformer --init-encoder runs/vision/ddm_soup.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data runs/dagger/policy_2.npz --data runs/dagger/policy_3.npz --data runs/dagger_lr25e-5_try/policy_2.npz --data runs/dagger_big/policy_1.npz --epochs 3 --set lr=1.25e-4 --out runs/student2/st_enc.pt
  - |
    skydodge train dagger --student runs/student2/st_enc.pt --teacher runs/teacher/teacher.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --data runs/dagger/policy_1.npz --data runs/dagger/policy_2.npz --data runs/dagger/policy_3.npz --data runs/dagger_lr25e-5_try/policy_2.npz --data runs/dagger_big/policy_1.npz --set rounds=1 --set steps=100000 --set epochs=3 --set lr=1.25e-4 --set seed=500 --out runs/student2/dagger
  - "cp runs/student2/dagger/ddm_1.pt policies/zoo/student-transformer.pt && skydodge export --policy student-transformer --out policies/zoo"
data: "the DDM's 710,000 steps (ddm.md) plus 100,000 steps flown by st_enc itself (787 episodes, 2.72 gates each; runs/student2/dagger/policy_1.json), every step labelled by the teacher; 5 % of episodes held out"
wall_time: "1,161 s (st_enc, 3 epochs on 710,000 steps) + ≈ 7 min rendering the DAgger round with 2 worker processes + 1,111 s (3 epochs on 810,000 steps) on 2 CPU cores, after the shared data, detector and DDM"
facts:
  - "AdamW lr 1.25e-4, weight decay 1e-2, lr ×0.5 every epoch (a third of 3 epochs), batch 512"
  - "validation action MSE 0.040 (st_enc) → 0.036 after the DAgger round (student-transformer.report.json); the pipeline's student from scratch: 0.080"
eval_command: |
  Measured with `skydodge eval --policy student-transformer --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
  Chosen on held-out layouts (`--seed-base 1000` and `2000`, with / without projectiles), not on these.
evals:
  "with projectiles": student-transformer.eval.projectiles.json
  "without projectiles": student-transformer.eval.no_projectiles.json
reports:
  "Training report (student-transformer.report.json)": student-transformer.report.json
notes: |
  3.31 / 2.89 gates per episode with / without projectiles (paper 1.1 / 1.3; target ≥ 3.0: met with
  projectiles, not without). The pipeline's student trained from scratch on 290,000 steps flew 0.85 / 0.84.
  Held-out layouts, with / without projectiles, seeds 1000–1019 | 2000–2019: st_enc (the DDM's encoder,
  3 epochs) 2.73 / 2.72 | –; after its DAgger round (shipped) 3.35 / 2.50 | 3.07 / 2.77; a second DAgger
  round flown by the shipped student (`--student runs/student2/dagger/ddm_1.pt`, +100,000 steps at
  3.15 gates each, 2 epochs) 2.90 / 2.26 | 2.98 / 2.23 (more missed gates); soups: st_enc + shipped
  2.93 / 2.71 | –, shipped + second round 2.91 / 2.57 | 2.92 / 2.30. None beat the shipped one.
  Tried earlier and not kept: the DDM's recipe of a longer fine-tune at a higher lr from the scratch
  student (`--init runs/vision/student-transformer.pt <rounds 0-7> --epochs 6 --set lr=5e-4`): validation
  MSE 0.080 → 0.056 but 0.90 / 0.59 gates. What made the difference is the DDM's encoder as the start:
  it was trained (through the teacher's head) to extract the teacher's latent from the history.

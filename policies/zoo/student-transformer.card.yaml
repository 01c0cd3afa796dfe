title: "student-transformer — vision student (transformer on 12 steps of [s_t ⊕ embedding], mean-pooled, MLP head → 4 rotor commands)"
summary: |
  Imitates the teacher's action directly from the last k = 12 control steps of the drone state and
  the frozen detector's 128-d frame embedding (camera and IMU only). Trained by MSE to the
  teacher's action on all pipeline data (teacher unrolls and the DAgger rounds' DDMP-visited states,
  every step labelled by the teacher).
commands:
  - "skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt"
  - "cp runs/vision/student-transformer.pt runs/vision/detector.pt policies/zoo/ && skydodge export --policy student-transformer --out policies/zoo"
data: "all 290,000 steps of the pipeline (teacher round 0 and 7 DAgger rounds, every step labelled by the teacher; see ddm.md); 5 % of episodes held out"
wall_time: "1,096 s (4 epochs) on 2 CPU cores, after the shared data and detector (ddm.md)"
facts:
  - "AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every epoch (a third of 4 epochs, rounded), batch 512"
  - "final validation action MSE 0.080 (student-transformer.report.json)"
eval_command: |
  Measured with `skydodge eval --policy student-transformer --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
evals:
  "with projectiles": student-transformer.eval.projectiles.json
  "without projectiles": student-transformer.eval.no_projectiles.json
reports:
  "Training report (student-transformer.report.json)": student-transformer.report.json
notes: |
  Passes 0.85 gates per episode (paper 1.1 / 1.3); misses the ≥ 3.0 target. Crashes: tilt 91, gate frames 81, missed gates 37 of 212 episodes.
  Tried and not kept: the DDM's recipe of a longer fine-tune at a higher lr (`skydodge train student
  --arch transformer --init runs/vision/student-transformer.pt <rounds 0-7> --epochs 6 --set lr=5e-4`,
  834 s): validation action MSE 0.080 → 0.056, but 0.90 / 0.59 gates (torch runtime), with 193 of
  228 episodes ending on a gate frame: imitating the action directly does not gain from the lower loss
  the way the DDM (through the teacher's head) did.

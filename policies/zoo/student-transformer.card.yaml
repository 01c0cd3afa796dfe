title: "student-transformer — vision student on the onboard detector's embedding (transformer on 12 steps of [s_t ⊕ embedding], mean-pooled, MLP head → 4 rotor commands), distilled across detectors from v1's"
summary: |
  The runtimes fly it with the detector as one graph, student-transformer-pipeline.onnx (int8:
  student-transformer-pipeline.int8.onnx; `skydodge export --policy student-transformer`).
  Outputs the rotor commands directly from the last k = 12 control steps of the drone state and the
  onboard detector's 128-d frame embedding (detector.md: the ranked detector; camera and IMU only),
  no teacher head at run time. It was distilled across detectors from the student shipped before it
  (v1/student-transformer.pt, v1/student-transformer.md: the DDM's encoder, then imitation of the
  teacher's actions and two DAgger rounds, reading detector-source's embedding): on the same stored
  camera frames it reads the ranked detector's embedding and learns the action v1's student outputs
  reading v1's detector. Its start is v1's weights (`--init`); the data are the DDM's (ddm.md).
commands:
  - "# the data: ddm.md (runs/chain/ddmp_flown, runs/chain2/ranked_clip_1.npz, runs/chain2/dagger_xc, each step as both detectors see it); v1's student: v1/student-transformer.md"
  - "skydodge train student --arch transformer --distill-from policies/zoo/v1/student-transformer.pt --data runs/chain2/ranked_clip_1.npz --data runs/chain2/dagger_xc/policy_1.npz --source-data runs/chain/ddmp_flown/policy_1.npz --source-data runs/chain2/dagger_xc/policy_1.old.npz --init policies/zoo/v1/student-transformer.pt --epochs 4 --set lr=3e-4 --out runs/chain2/st_xc.pt"
  - "cp runs/chain2/st_xc.pt policies/zoo/student-transformer.pt && cp runs/chain2/st_xc.json policies/zoo/student-transformer.report.json && skydodge export --policy student-transformer --out policies/zoo"
data: "the DDM's 450,000 steps (ddm.md): 300,000 flown by v1's DDMP, 150,000 by the first cross-detector DDM, each embedded by both detectors; the targets are v1's student's actions, not the teacher's; 5 % of episodes held out"
wall_time: "1,341 s (4 epochs on 450,000 steps) on 2 CPU cores, after the DDM's data (ddm.md)"
facts:
  - "AdamW, weight decay 1e-2, lr 3e-4 halving every epoch, batch 512; loss = MSE to v1's student's action"
  - "validation action MSE to v1's student 0.0032 (student-transformer.report.json); v1's own error to the teacher's action on its data was 0.032"
  - "parity: the pipeline graph 6.0e-7 against torch, the int8 pipeline 0.040 against the float one (export's tolerance 0.08)"
eval_command: |
  Measured with `skydodge eval --policy student-transformer --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; target ≥ 3.0 gates; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
evals:
  "with projectiles": student-transformer.eval.projectiles.json
  "without projectiles": student-transformer.eval.no_projectiles.json
  "int8 (--runtime onnx-int8), with projectiles": student-transformer.int8.eval.projectiles.json
  "int8 (--runtime onnx-int8), without projectiles": student-transformer.int8.eval.no_projectiles.json
reports:
  "Training report (student-transformer.report.json)": student-transformer.report.json
notes: |
  4.32 / 4.47 gates per episode with / without projectiles (target ≥ 3.0 met in both; paper 1.1 / 1.3),
  time to gate 1.57 / 1.51 s; v1's student flew 4.30 / 4.67 on the same seeds on v1's detector.
  Chosen as the first try, not among several: the recipe is the DDM's (ddm.md) with v1's student as
  the source and the start. The int8 graph follows v1's recipe (v1/student-transformer.md: int8
  weights per output channel, 7-bit, input projection kept float).
  The float eval JSONs here were measured on runs/chain2/z2, a copy of the zoo holding the same
  graphs (student-transformer-pipeline.onnx md5-identical to the shipped one), before the files were moved in.

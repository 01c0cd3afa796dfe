title: ddm — Drone Dynamics Module on the onboard detector's embedding (4-layer Transformer on 12 steps of [s_t ⊕ embedding] → ẑ ∈ R^8, distilled across detectors from v1's DDM); DDMP = teacher head on (s_t, ẑ)
summary: |
  The Drone Dynamics Module reads the last k = 12 control steps (0.5 s at 24 Hz) of the drone state
  s_t (13) and the onboard detector's 128-d frame embedding (detector.md: the ranked detector), and
  predicts the teacher's privileged latent z_t. The DDMP flies the teacher's frozen policy head on
  (s_t, ẑ_t): camera and IMU only. The head is the curriculum teacher's (runs/teacher/teacher.pt,
  before the shipped teacher's speed fine-tune); it ships inside ddm.pt and is exported as
  ddm-head.onnx. The runtimes fly detector, DDM and head as one graph, ddmp-pipeline.onnx
  (`skydodge export --policy ddmp`; int8: ddmp-pipeline.int8.onnx).
  It was not trained on the teacher's z but distilled across detectors from the DDM shipped before
  it (v1/ddm.pt, v1/ddm.md: trained on teacher-labelled steps read through detector-source's
  embedding, then distilled to 4 layers): on the same stored camera frames, this DDM reads the ranked
  detector's embedding and learns what v1's DDM outputs reading its own detector's (v1/detector.pt),
  ẑ and, 3× weighted, the head's action on (s, ẑ). The data are 300,000 steps flown by v1's DDMP
  and 150,000 flown by this DDM's first version (a DAgger round: v1's DDM labels the states the new
  one visits), every step's frame kept and embedded by both detectors (`skydodge dataset reembed`).
commands:
  - "# v1's DDM and onboard detector: v1/ddm.md, v1/detector.md (their last commands copy them to policies/zoo/v1)"
  - "skydodge train dagger --ddm policies/zoo/v1/ddm.pt --detector policies/zoo/v1/detector.pt --set rounds=1 --set steps=300000 --set epochs=0 --set store_frames=true --set seed=5000 --out runs/chain/ddmp_flown   # v1's DDMP flies 300,000 steps with their frames; only its data are used"
  - "skydodge dataset reembed --data runs/chain/ddmp_flown/policy_1.npz --detector policies/zoo/detector.pt --out runs/chain2/ranked_clip_1.npz   # the same steps, embedded by the onboard detector"
  - "skydodge train ddm --distill-from policies/zoo/v1/ddm.pt --source-data runs/chain/ddmp_flown/policy_1.npz --data runs/chain2/ranked_clip_1.npz --init-encoder policies/zoo/v1/ddm.pt --set layers=4 --epochs 6 --set lr=3e-4 --set action_weight=3 --out runs/chain2/ddm_xc.pt"
  - "skydodge train dagger --ddm runs/chain2/ddm_xc.pt --detector policies/zoo/detector.pt --set rounds=1 --set steps=150000 --set epochs=0 --set store_frames=true --set seed=5200 --out runs/chain2/dagger_xc   # it flies 150,000 steps; only its data are used"
  - "skydodge dataset reembed --data runs/chain2/dagger_xc/policy_1.npz --detector policies/zoo/v1/detector.pt --out runs/chain2/dagger_xc/policy_1.old.npz   # those steps as v1's detector sees them"
  - "skydodge train ddm --distill-from policies/zoo/v1/ddm.pt --data runs/chain2/ranked_clip_1.npz --data runs/chain2/dagger_xc/policy_1.npz --source-data runs/chain/ddmp_flown/policy_1.npz --source-data runs/chain2/dagger_xc/policy_1.old.npz --init runs/chain2/ddm_xc.pt --epochs 4 --set lr=1.5e-4 --set action_weight=3 --out runs/chain2/ddm_xc2.pt"
  - "cp runs/chain2/ddm_xc2.pt policies/zoo/ddm.pt && cp runs/chain2/ddm_xc2.json policies/zoo/ddm.report.json && skydodge export --policy ddmp --out policies/zoo"
data: "450,000 control steps with their camera frames: 300,000 flown by v1's DDMP on v1's onboard detector (1,786 episodes, 4.42 gates each; runs/chain/ddmp_flown/policy_1.json) and 150,000 flown by the first cross-detector DDM, ddm_xc, on the ranked detector (1,007 episodes, 3.72 gates each; runs/chain2/dagger_xc/policy_1.json), with projectiles, seeds 5000 and 5200; each step embedded by both detectors; 5 % of episodes held out"
wall_time: "flying 29 min (300,000 steps) and 22 min (150,000), re-embedding 7 min and 3 min, ddm_xc 862 s (6 epochs on 300,000 steps), ddm_xc2 967 s (4 epochs on 450,000) on 2 CPU cores; v1's DDM before it: v1/ddm.md"
facts:
  - "AdamW, weight decay 1e-2, lr ×0.5 every third of the epochs (rounded), batch 512; loss = MSE(ẑ, ẑ_v1) + 3 · MSE(clip(head(s, ẑ)), clip(head(s, ẑ_v1))), where ẑ_v1 is v1's DDM on the same steps read through v1's detector"
  - "validation (held-out episodes of its data) ẑ MSE to v1's DDM 0.0031, action-space MSE 0.0033 (ddm_xc: 0.0036 / 0.0036 on its 300,000 steps); ddm.report.json"
  - "held-out layouts (seeds 1000-1019, with / without projectiles, `skydodge eval --policy ddmp --runtime onnx --zoo Z --seed-base 1000 [--no-projectiles] --json` on a copy Z of the zoo holding it and the ranked detector, 2026-12-17): 4.26 / 3.87 gates; v1's DDMP on v1's detector read 4.21 / 4.11 there (2026-12-16; v1/detector.md), on detector-source 4.16 / 3.86 (v1/ddm.md). ddm_xc, before the DAgger round: 3.41 / 3.38 on the protocol's seeds, 3.98 / 3.78 on seeds 1000"
  - "the same path on the first ranked detector (runs/mirror60, with its weaker next gate: 0.830 plain) flew 3.58 / 3.69 and 3.49 / 3.22 after its DAgger round (detector.md)"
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
  The distillation across detectors (ddm.report.json): ddm.report.json
notes: |
  Meets ≥ 3.5 gates with projectiles (4.47), ≥ 4.0 without (4.40) and time to gate ≤ 1.6 s
  (1.53 / 1.50 s): 3.4× the paper's DDMP (1.3 / 1.3 gates). v1's DDMP flew 4.26 / 4.36 (1.55 / 1.51 s)
  on the same seeds; on held-out seeds 1000-1019 it reads 4.26 / 3.87 against v1's 4.21 / 4.11 (facts), a difference below the noise (≈ 0.4 gates on 20 layouts, v1/ddm.md). The int8 graph
  (`--runtime onnx-int8`, the recipe of v1/ddm.md: int8 weights per output channel in every MatMul
  but the input projection, 7-bit) is exported with parity 0.054 against the float pipeline
  (tolerance 0.08).
  The two `train dagger` commands ran with `--set epochs=1` (a fine-tune through the shipped teacher's
  head, which the recipe never used); `train dagger` now refuses that for a DDM that flies another
  head, and `epochs=0` flies and labels the same steps (same seeds) without it.
  The float eval JSONs here were measured on runs/chain2/z2, a copy of the zoo holding the same
  graphs (ddmp-pipeline.onnx md5-identical to the shipped one), before the files were moved in.

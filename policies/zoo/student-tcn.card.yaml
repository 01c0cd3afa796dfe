title: "student-tcn — vision student on the onboard detector's embedding (TCN on 12 steps of [s_t ⊕ embedding], newest step ⊕ mean, MLP head → 4 rotor commands), distilled across detectors from v1's"
summary: |
  The runtimes fly it with the detector as one graph, student-tcn-pipeline.onnx
  (`skydodge export --policy student-tcn`). Outputs the rotor commands directly from the last k = 12
  control steps of the drone state and the onboard detector's 128-d frame embedding (detector.md: the
  ranked detector; camera and IMU only): three dilated causal 1-D convolutions, the newest step's
  encoding beside the mean over the 12 (readout last+mean), MLP head. It was distilled across
  detectors from the TCN shipped before it (v1/student-tcn.pt, v1/student-tcn.md: imitation of the
  teacher's actions and four DAgger rounds of its own, reading detector-source's embedding): on the
  same stored camera frames it reads the ranked detector's embedding and learns the action v1's TCN
  outputs reading v1's detector. Its start is v1's weights (`--init`); the data are the DDM's (ddm.md)
  and one DAgger round the TCN flew itself: distilled on the DDM's data alone it flew 0.05 gates.
commands:
  - "# the data: ddm.md (runs/chain/ddmp_flown, runs/chain2/ranked_clip_1.npz, runs/chain2/dagger_xc, each step as both detectors see it); v1's TCN: v1/student-tcn.md"
  - "skydodge train student --arch tcn --distill-from policies/zoo/v1/student-tcn.pt --data runs/chain2/ranked_clip_1.npz --data runs/chain2/dagger_xc/policy_1.npz --source-data runs/chain/ddmp_flown/policy_1.npz --source-data runs/chain2/dagger_xc/policy_1.old.npz --init policies/zoo/v1/student-tcn.pt --epochs 4 --set lr=3e-4 --out runs/chain2/tcn_xc.pt"
  - "skydodge train dagger --student runs/chain2/tcn_xc.pt --detector policies/zoo/detector.pt --set rounds=1 --set steps=60000 --set beta=0.5 --set epochs=1 --set store_frames=true --set seed=5300 --out runs/chain2/dagger_tcn   # it flies 60,000 steps, the teacher's action on half of them; only its data are used"
  - "skydodge dataset reembed --data runs/chain2/dagger_tcn/policy_1.npz --detector policies/zoo/v1/detector.pt --out runs/chain2/dagger_tcn/policy_1.old.npz   # those steps as v1's detector sees them"
  - "skydodge train student --arch tcn --distill-from policies/zoo/v1/student-tcn.pt --data runs/chain2/ranked_clip_1.npz --data runs/chain2/dagger_xc/policy_1.npz --data runs/chain2/dagger_tcn/policy_1.npz --source-data runs/chain/ddmp_flown/policy_1.npz --source-data runs/chain2/dagger_xc/policy_1.old.npz --source-data runs/chain2/dagger_tcn/policy_1.old.npz --init runs/chain2/tcn_xc.pt --epochs 4 --set lr=3e-4 --out runs/chain2/tcn_xd.pt"
  - "cp runs/chain2/tcn_xd.pt policies/zoo/student-tcn.pt && cp runs/chain2/tcn_xd.json policies/zoo/student-tcn.report.json && skydodge export --policy student-tcn --out policies/zoo"
data: "the DDM's 450,000 steps (ddm.md: 300,000 flown by v1's DDMP, 150,000 by the first cross-detector DDM) and 60,000 flown by tcn_xc itself with the teacher's action flown on half of them (1,842 episodes, 0.27 gates each; runs/chain2/dagger_tcn/policy_1.json), each step embedded by both detectors; the targets are v1's TCN's actions, not the teacher's; 5 % of episodes held out"
wall_time: "tcn_xc 347 s (4 epochs on 450,000 steps), its DAgger round 8 min of flying and 1 min of re-embedding, tcn_xd 431 s (4 epochs on 510,000) on 2 CPU cores, after the DDM's data (ddm.md)"
facts:
  - "AdamW, weight decay 1e-2, lr 3e-4 halving every epoch, batch 512; loss = MSE to v1's TCN's action"
  - "validation action MSE to v1's TCN: tcn_xc 0.0062 (on the DDM's data), tcn_xd 0.0040 (with its own round; student-tcn.report.json); v1's own error to the teacher's action was 0.050"
  - "what the DAgger round did (protocol seeds, with projectiles, `skydodge eval --policy student-tcn --runtime onnx --zoo Z --projectiles --json` on a copy Z of the zoo holding each): tcn_xc 0.05 gates (287 of 313 episodes flew past the first gate), the same distillation from scratch at lr 1e-3 (`--set readout=last+mean --set lr=1e-3` without --init, `--out runs/chain2/tcn_xs.pt`, 420 s) 0.01; after the round 2.85. The TCN learned on another pilot's flights fails at once, as v1's first fit did (0.04 gates, v1/student-tcn.md). A likely reason, not measured: its newest-step readout sees the previous action in s_t, which on another pilot's flights is that pilot's"
eval_command: |
  Measured with `skydodge eval --policy student-tcn --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
evals:
  "with projectiles": student-tcn.eval.projectiles.json
  "without projectiles": student-tcn.eval.no_projectiles.json
reports:
  "Training report (student-tcn.report.json)": student-tcn.report.json
notes: |
  One DAgger round, chosen as the first try that flew: v1's TCN flew four rounds of its own. More
  rounds were not tried (the paper's TCN: 0.2 gates; no target is set for the TCN).

title: "v1/student-tcn — shipped until 2026-12-17 (now the source the shipped student-tcn is distilled from): vision student (TCN on 12 steps of [s_t ⊕ embedding], newest step ⊕ mean, MLP head → 4 rotor commands)"
summary: |
  The runtimes fly it with the detector as one graph, student-tcn-pipeline.onnx
  (`skydodge export --policy student-tcn`), which flies the very episodes the two graphs flew (its
  eval JSONs here came out the same to the last digit when rerun on it, 2026-12-16).
  Imitates the teacher's action directly from the last k = 12 control steps of the drone state and
  the frozen detector's 128-d frame embedding (camera and IMU only): three dilated causal 1-D
  convolutions, the newest step's encoding beside the mean over the 12 (readout last+mean), MLP head.
  Trained by MSE to the teacher's action on the steps the DDMP soups and the student Transformer
  flew, every step labelled by the teacher, then four DAgger rounds of its own.
commands:
  - "skydodge train dagger --student runs/student3/ddm_1.pt --teacher runs/teacher/teacher.pt --data runs/dagger_soup2/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=900 --out runs/student4   # data: 150,000 steps the student Transformer flew (student-transformer.md)"
  - "skydodge train student --arch tcn --data runs/dagger_soup/policy_1.npz --data runs/dagger_soup2/policy_1.npz --data runs/student3/policy_1.npz --data runs/student4/policy_1.npz --epochs 3 --set lr=1e-3 --set readout=last+mean --out runs/tcn2/student-tcn.pt"
  - "skydodge train dagger --student runs/tcn2/student-tcn.pt --teacher runs/teacher/teacher.pt <the same 4 --data> --set rounds=1 --set steps=100000 --set beta=0.5 --set epochs=3 --set lr=2.5e-4 --set seed=1100 --out runs/tcn3"
  - "skydodge train dagger --student runs/tcn3/ddm_1.pt --teacher runs/teacher/teacher.pt <the same 4 --data> --data runs/tcn3/policy_1.npz --set rounds=1 --set steps=100000 --set beta=0.25 --set epochs=3 --set lr=2.5e-4 --set seed=1200 --out runs/tcn4"
  - "skydodge train dagger --student runs/tcn4/ddm_1.pt --teacher runs/teacher/teacher.pt <the same 4 --data> --data runs/tcn3/policy_1.npz --data runs/tcn4/policy_1.npz --set rounds=1 --set steps=100000 --set beta=0.0 --set epochs=3 --set lr=2.5e-4 --set seed=1300 --out runs/tcn5"
  - "skydodge train dagger --student runs/tcn5/ddm_1.pt --teacher runs/teacher/teacher.pt <the same 4 --data> --data runs/tcn3/policy_1.npz --data runs/tcn4/policy_1.npz --data runs/tcn5/policy_1.npz --set rounds=1 --set steps=100000 --set beta=0.0 --set epochs=3 --set lr=2.5e-4 --set seed=1400 --out runs/tcn6"
  - "cp runs/tcn6/ddm_1.pt policies/zoo/student-tcn.pt && skydodge export --policy student-tcn --out policies/zoo   # make train-vision runs all of these"
  - "mkdir -p policies/zoo/v1 && cp policies/zoo/student-tcn.pt policies/zoo/v1/student-tcn.pt   # 2026-12-17: kept as the source of the vision chain on the ranked detector (../ddm.md)"
data: "750,000 steps flown by the DDMP's first and second soups and by the student Transformer's second and third rounds (ddm.md, student-transformer.md; 300,000 + 150,000 + 150,000 + 150,000), then 4 DAgger rounds × 100,000 steps flown by the TCN itself with the teacher's action flown on 50 %, 25 %, 0 %, 0 % of the steps (its own episodes passed 0.89, 0.61, 1.19, 2.50 gates; runs/tcnN/policy_1.json): 1,150,000 steps in all, every step labelled by the curriculum teacher; 5 % of episodes held out"
wall_time: "210 s (first fit, 3 epochs on 750,000 steps), then per DAgger round ≈ 7-11 min rendering with 2 worker processes + 296-769 s of training (3 epochs on all the data so far; the 769 s shared the machine with a test run); ≈ 55 min in all on 2 CPU cores, after the data of the DDM and the student Transformer"
facts:
  - "AdamW, weight decay 1e-2, batch 512; first fit lr 1e-3, the DAgger fine-tunes lr 2.5e-4, lr ×0.5 every epoch"
  - "validation action MSE 0.039 after the first fit, then 0.039, 0.040, 0.040, 0.050 after the rounds (each on its own, larger data; student-tcn.report.json is the last)"
  - "choosing (seeds 1000-1019, then 2000-2019, with / without projectiles, `skydodge eval --policy student-tcn --runtime onnx --zoo Z --seed-base B [--no-projectiles] --json` on a copy Z of the zoo): the first fit 0.04 / 0.03 (it hit the gate frames: 299 of 405 episodes); after round 1 0.79 / 0.76; round 2 1.27 / 1.08; round 3 2.75 / 2.12 and 2.55 / 2.37; round 4 (shipped) 2.72 / 2.40 and 2.70 / 2.24"
eval_command: |
  Measured with `skydodge eval --policy student-tcn --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
evals:
  "with projectiles": student-tcn.eval.projectiles.json
  "without projectiles": student-tcn.eval.no_projectiles.json
reports:
  "Training report (student-tcn.report.json)": student-tcn.report.json
notes: |
  The TCN trained before (the pipeline's `skydodge train vision` step: 4 epochs at lr 1e-4 halving every epoch on the pipeline's 290,000 steps, mean readout) crashed on take-off in every episode (validation action MSE 0.25, 0.00 gates). What changed: a tenfold learning rate (validation MSE 0.039 in 3 epochs), data flown by good vision pilots, the newest step beside the mean, and above all DAgger rounds of its own: from scratch it reached the gates and hit their frames; each round it flew taught it the corrections (0.04 → 0.79 → 1.27 → 2.75 → 2.72 gates on seeds 1000-1019). The paper's TCN passed 0.2 gates. On the protocol it flies 3.34 / 3.04 gates on the onboard detector (detector.md), 2.77 / 2.68 on detector-source, the one it was trained on. Most of its lost episodes miss a gate (flies past it) or hit a gate frame.

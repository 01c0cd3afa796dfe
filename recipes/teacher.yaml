# The shipped teacher: the three-phase PPO curriculum, a phase-3 fine-tune for speed, its graphs.
#   skydodge train --recipe recipes/teacher.yaml [--dry-run] [--from STEP] [--only STEP] [--budget tiny]
# About 45 min on 2 CPU cores. Its card: policies/zoo/teacher.md (record teacher.json).
# A step: `run` (one skydodge command), `makes` (files it writes; all present = skipped), `ships`
# ({zoo file: made file}, copied into the zoo), `reports` ({model: {label: JSON}} folded into its record).
name: teacher
about: PPO teacher with the curriculum (hover, navigate, evade + navigate), then gamma 0.95 for speed.
paths: {runs: runs, zoo: policies/zoo}

budgets:
  tiny:
    about: a few hundred env steps per phase, into runs/tiny (the shipped zoo is left alone)
    paths: {runs: runs/tiny, zoo: runs/tiny/zoo}
    args:
      train teacher: [--steps, "256", --set, n_envs=8, --set, n_steps=16, --set, batch_size=64, --set, n_epochs=1,
                      --no-progress]

steps:
  - name: curriculum
    about: all three phases with SB3's PPO and TrainConfig's defaults (the shipped teacher predates the batched learner). Its teacher.pt is the vision recipe's teacher
      (the DDMP flies its head); phase3.zip is where the fine-tune starts.
    run: [skydodge, train, teacher, --learner, sb3, --out, "{runs}/teacher", --seed, "0"]
    makes: ["{runs}/teacher/teacher.pt", "{runs}/teacher/phase3.zip", "{runs}/teacher/summary.json",
            "{runs}/teacher/curves.png"]
    ships: {teacher.curves.png: "{runs}/teacher/curves.png"}
    reports: {teacher: {Curriculum summary: "{runs}/teacher/summary.json"}}

  - name: speed
    about: phase 3 again from the curriculum's weights with a shorter horizon (gamma 0.98 -> 0.95), 6 M steps.
    run: [skydodge, train, teacher, --learner, sb3, --phase, "3", --init, "{runs}/teacher/phase3.zip",
          --set, "gamma=[0.99,0.99,0.95]", --steps, "6000000", --out, "{runs}/teacher_fast95"]
    makes: ["{runs}/teacher_fast95/teacher.pt", "{runs}/teacher_fast95/summary.json",
            "{runs}/teacher_fast95/curves.png"]
    ships:
      teacher.pt: "{runs}/teacher_fast95/teacher.pt"
      teacher.speed_curves.png: "{runs}/teacher_fast95/curves.png"
    reports: {teacher: {Speed fine-tune summary: "{runs}/teacher_fast95/summary.json"}}

  # The shipped graphs were exported before exports wrote each input's meaning into the ONNX metadata; it was
  # written into them afterwards, the graphs unchanged (commit 653d869). A rerun of these steps writes it itself.
  - name: export
    about: teacher.onnx (state, privileged -> action, z) and teacher-head.onnx; parity into teacher.json.
    run: [skydodge, export, --policy, teacher, --zoo, "{zoo}", --out, "{zoo}"]
    makes: ["{zoo}/teacher.onnx", "{zoo}/teacher-head.onnx"]

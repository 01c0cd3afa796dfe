# The CTBR teacher (issue 33): the batched learner's three-phase curriculum with action ctbr (collective thrust +
# body rates through the flight-controller model), its graphs. Its own zoo, policies/zoo/ctbr/ (fly it with
# --zoo policies/zoo/ctbr: the world takes the action space from the policy's files).
#   skydodge train --recipe recipes/teacher-ctbr.yaml [--dry-run] [--from STEP] [--only STEP] [--budget tiny]
# About 18 min on 2 CPU cores (1,097 s measured while the VM was shared with another training run). Its card:
# policies/zoo/ctbr/teacher.md (record teacher.json).
# A step: `run` (one skydodge command), `makes` (files it writes; all present = skipped), `ships`
# ({zoo file: made file}, copied into the zoo), `reports` ({model: {label: JSON}} folded into its record).
name: teacher-ctbr
about: PPO teacher commanding collective thrust + body rates, the batched curriculum (hover, navigate, evade + navigate).
paths: {runs: runs, zoo: policies/zoo/ctbr}

budgets:
  tiny:
    about: a few hundred env steps per phase, into runs/tiny (the shipped zoo is left alone)
    paths: {runs: runs/tiny, zoo: runs/tiny/zoo/ctbr}
    args:
      train teacher: [--steps, "256", --set, n_envs=8, --set, n_steps=16, --set, batch_size=64, --set, n_epochs=1,
                      --no-progress]

steps:
  - name: curriculum
    about: all three phases with the batched learner (policies/ppo.py) in a CTBR world. PPOConfig's own fields are
      pinned to the values it was trained with (its defaults then, runs/teacher_ctbr/train_config.json; since
      2bdeffd phase 3 defaults to two passes, not three), so that a change of the defaults does not change what
      this step makes; the rest are TrainConfig's.
    run: [skydodge, train, teacher, --action, ctbr, --out, "{runs}/teacher_ctbr", --seed, "0",
          --set, "phase_steps=[2000000,6000000,3000000]", --set, n_envs=2048, --set, n_steps=16,
          --set, batch_size=1024, --set, "n_epochs=[1,1,3]", --set, "learning_rate=[0.001,0.001,0.0003]",
          --set, lr_schedule=constant, --set, scale_rewards=true, --set, "critic_hidden=[128,128]",
          --set, critic_activation=tanh, --set, "phase_log_std=[null,-1.5,null]", --set, torch_threads=1]
    makes: ["{runs}/teacher_ctbr/teacher.pt", "{runs}/teacher_ctbr/phase3.pt", "{runs}/teacher_ctbr/summary.json",
            "{runs}/teacher_ctbr/curves.png"]
    ships:
      teacher.pt: "{runs}/teacher_ctbr/teacher.pt"
      teacher.curves.png: "{runs}/teacher_ctbr/curves.png"
    reports: {teacher: {Curriculum summary: "{runs}/teacher_ctbr/summary.json"}}

  # --tol 1e-4: on export's random inputs this teacher's raw actions reach ±689 (the rotor teacher's ±20), where
  # float32 rounding alone is 9e-5 (1.3e-7 of it); clipped to [-1, 1], as the runtimes fly them, the graphs
  # differ by at most 2.2e-5.
  - name: export
    about: teacher.onnx (state, privileged -> action, z) and teacher-head.onnx, each with metadata action=ctbr;
      parity into teacher.json.
    run: [skydodge, export, --policy, teacher, --zoo, "{zoo}", --out, "{zoo}", --tol, "1e-4"]
    makes: ["{zoo}/teacher.onnx", "{zoo}/teacher-head.onnx"]

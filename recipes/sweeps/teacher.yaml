# skydodge sweep recipes/sweeps/teacher.yaml --out runs/sweep  (tools/sweep.py; docs/cluster.md)
# The teacher's PPO learning rate x epochs per update on the hover phase, each trial scored by eval's protocol.
# A small budget for one machine; on a cluster raise steps, phases and eval.layouts.
phases: [1]
steps: 200000
train: {n_envs: 64, n_steps: 64, batch_size: 1024}
search:
  learning_rate: {grid: [1.0e-4, 3.0e-4, 1.0e-3]}
  n_epochs: {grid: [3, 5]}
samples: 1
eval: {layouts: 4, seconds: 10.0, seed_base: 1000, projectiles: false}
metric: final_ep_return
mode: max
cpus_per_trial: 1

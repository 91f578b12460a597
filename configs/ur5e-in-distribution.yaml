# Does the CPU-sized policy learn its training tasks at all? Two training tasks of the UR5e twin,
# each also evaluated in distribution (tasks.in_distribution: 20 trials per task, with context
# demonstrations of their own that were never trained on), and one held-out task beside them.
# The sizing run for the tables: the held-out rows mean something only once Vanilla solves its
# training tasks (the paper's backbone reaches 86-92 % in distribution).
#
#   ravla compose configs/ur5e-in-distribution.yaml
name: ur5e-in-distribution
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [open-drawer, press-button]
  in_distribution: [open-drawer, press-button]
  held_out: [close-drawer]
source: {kind: scripted, demos_per_task: 20}
context: {demos_per_task: 4}
segments: {horizon: 16, stride: 4}
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256, tau: 0.01}
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
pretrain: {steps: 1500, batch_size: 32, threads: 1}
fit_retriever: {steps: 300, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 1500, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 20
  replan_every: 8
  workers: 1
  sctx_samples: 200
  latency_runs: 10
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

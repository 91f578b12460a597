# The whole pipeline at small size on the UR5e twin: three training tasks, one held-out task
# (close-drawer, one of the paper's four; open-drawer shares its motion), a few demos and trials.
# Under 15 minutes on a 2-core CPU machine; ends with the results table printed.
#
#   ravla compose configs/quickstart.yaml
#
# Outputs under stores/quickstart/ (report in stores/quickstart/report/report.md). The numbers at
# this size say that the pipeline runs, not how the methods rank: see ur5e-leave-one-out.yaml.
name: quickstart
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [open-drawer, press-button, push-to-mark]
  held_out: [close-drawer]
source: {kind: scripted, demos_per_task: 8}
context: {demos_per_task: 4}                 # N = 4 as the paper's UR5e table
segments: {horizon: 16, stride: 4}
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256}
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}
  # prior (methods[i].prior): RA-VLA starts at the retrieved mean chunk, no noise; the others at N(0, I)
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  # reference: the nearest retrieved chunk executed as it is, no head (how far copying gets)
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# one torch thread: on a busy 2-core machine two threads made a pretrain step 4-5x slower (spinning)
pretrain: {steps: 300, batch_size: 32, threads: 1}
fit_retriever: {steps: 200, batch_size: 64, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 300, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 6
  replan_every: 8
  workers: 1
  sctx_samples: 200
  latency_runs: 10
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

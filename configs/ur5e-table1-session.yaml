# Paper tables 1 and 3 on the UR5e twin at the size one 3-hour session of this 2-core CPU machine
# allows (the full matrix is configs/ur5e-table1.yaml): the paper's four tasks held out (group
# `heldout`), trained on the eight extra tasks, 3 context demonstrations per held-out task, 20
# trials per task and method (the same seeds for every method); two training tasks also evaluated
# in distribution (tasks.in_distribution) to show what the CPU-sized policy learned at all; table 3
# as the row ra-vla-no-adhere (RA-VLA without L_adhere).
#
#   ravla compose configs/ur5e-table1-session.yaml
name: ur5e-table1-session
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [train-extra]
  held_out: [heldout]
  in_distribution: [open-drawer, press-button]
source: {kind: scripted, demos_per_task: 30}
context: {demos_per_task: 3}                 # three demonstrations per held-out task (table 1)
segments: {horizon: 16, stride: 4}
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 512, tau: 0.01}  # tau: appendix E
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-g, grounding: {kind: ricl, lambda_w: 1.0}}                                  # appendix E
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  - {name: ra-vla-no-adhere, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.0, margin: 0.01}}  # table 3
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# one torch thread per process: two threads on this 2-core machine spin and run several times slower
pretrain: {steps: 1500, batch_size: 32, threads: 1}
fit_retriever: {steps: 600, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 1000, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 20
  replan_every: 8
  workers: 2
  sctx_samples: 500
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

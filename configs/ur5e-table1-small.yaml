# Paper table 1 on the UR5e twin, sized to finish inside one 3-hour session on a shared 2-core
# CPU machine (the full matrix, configs/ur5e-table1.yaml, takes several hours here): the paper's
# four tasks held out (group `heldout`), trained on the eight extra tasks; 3 context
# demonstrations per held-out task; the action-aware rows of the matrix plus vanilla and the
# replay reference; 10 trials per task (the paper's table needs >= 20: this is the small run).
#
#   ravla compose configs/ur5e-table1-small.yaml
name: ur5e-table1-small
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [train-extra]
  held_out: [heldout]
source: {kind: scripted, demos_per_task: 10}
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
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
pretrain: {steps: 800, batch_size: 32, threads: 1}
fit_retriever: {steps: 300, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 800, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 10
  replan_every: 8
  workers: 1
  sctx_samples: 500
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

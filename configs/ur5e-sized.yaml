# The UR5e twin's tables at the size where the CPU policy learns its training tasks (#14's
# sizing: Vanilla >= 70 % in distribution). Two training tasks (open-drawer, press-button) x 60
# demonstrations, each also evaluated in distribution; the paper's four tasks held out (group
# `heldout`), N = 4 context demonstrations per task as the paper's UR5e setup; 20 trials per task
# and method with the same seeds for every method; table 3 as the row ra-vla-no-adhere.
# The backbone is trained on every frame (pretrain.stride: 1) with images shifted by up to 4
# pixels (pretrain.shift: 4): the sizing runs in docs/results/README.md say why.
#
#   ravla compose configs/ur5e-sized.yaml
name: ur5e-sized
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [open-drawer, press-button]
  in_distribution: [open-drawer, press-button]
  held_out: [heldout]
source: {kind: scripted, demos_per_task: 60}
context: {demos_per_task: 4}                 # N = 4 for the UR5e (sec. 4.1)
segments: {horizon: 16, stride: 4}           # h = 16, s = 4 (sec. 4.1, appendix E)
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256, tau: 0.01}  # tau: appendix E
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-g, grounding: {kind: ricl, lambda_w: 1.0}}                                  # appendix E
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}  # appendix E
  - {name: ra-vla-no-adhere, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.0, margin: 0.01}}  # table 3
  # reference: the nearest retrieved chunk executed as it is, no head (how far copying gets)
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# one torch thread per process: two threads on this 2-core machine spin and run several times slower
pretrain: {steps: 4000, batch_size: 32, threads: 1, stride: 1, shift: 4}
fit_retriever: {steps: 300, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 1000, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 20
  replan_every: 8
  workers: 2
  sctx_samples: 500
  latency_runs: 10
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

# Sizing the frozen backbone (issue: the paper's frozen f_φ): the Vanilla VLA alone, trained on all
# eight of the twin's extra training tasks (group `train-extra`, what table 1 trains on) and
# evaluated in distribution on four of them (a drawer, a button, a push and a pick), 20 trials
# each, beside the expert and random references. Table 1 runs at the size where this reaches 70 %.
#
#   ravla compose configs/ur5e-frozen-sizing.yaml
#   ravla compose configs/ur5e-frozen-sizing.yaml -o name=ur5e-frozen-sizing-g4 -o backbone.grid=4
name: ur5e-frozen-sizing
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [train-extra]
  in_distribution: [open-drawer, press-button, push-to-mark, put-block-bin]
  held_out: []
source: {kind: scripted, demos_per_task: 30}
context: {demos_per_task: 4}
segments: {horizon: 16, stride: 4}
backbone: {kind: efficientnet-lite0}       # frozen, ImageNet-pretrained, features cached once
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256, tau: 0.01}
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
pretrain: {steps: 4000, batch_size: 32, threads: 1}
fit_retriever: {steps: 0, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 0, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 20
  replan_every: 8
  workers: 1
  sctx_samples: 100
  latency_runs: 0
  videos: false
  keep_rollouts: 0
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

# Paper table 1 on the UR5e twin: a held-out task group (the paper's four tasks, group
# `heldout`), trained on the twin's extra training tasks only; 3 context demonstrations per
# held-out task; at least 20 trials per task. The matrix: retriever {visual (off-the-shelf),
# action-aware (ours)} x method {RAEA, RICL-G, RICL-R}, plus vanilla and RA-VLA (action-aware).
#
#   ravla compose configs/ur5e-table1.yaml
#
# `visual` pools the frozen backbone's input tokens, standing in for the paper's off-the-shelf
# SigLIP 2 (its weights cannot be downloaded here; `siglip2` is the plugin for machines that have them).
name: ur5e-table1
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [train-extra]
  held_out: [heldout]
source: {kind: scripted, demos_per_task: 30}
context: {demos_per_task: 3}                 # three demonstrations per held-out task (table 1)
segments: {horizon: 16, stride: 4}
# the paper's frozen f_φ: ImageNet-pretrained EfficientNet-Lite0 beside MiniLM, nothing of it trained,
# features cached once (docs/model.md); `-o backbone.kind=tiny` is the from-scratch CPU deviation
backbone: {kind: efficientnet-lite0}
# Model and training sizes fit this 2-core CPU machine (one pretrain step of the 16-block, 256-wide
# head with the backbone took ~2 s here, this one ~0.27 s; a retriever step at hidden 256, batch 256
# took ~3 s). On a GPU machine use appendix E's:
#   retriever hidden 512 / heads 8 / intermediate 1024, head layers 16 / hidden 256 / heads 8,
#   pretrain and fit_policy 2000 steps at batch 64, fit_retriever 1000 at batch 256.
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 512, tau: 0.01}  # tau: appendix E
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea-visual, grounding: {kind: concat, k: 1}, retriever: {kind: visual}}
  - {name: ricl-g-visual, grounding: {kind: ricl, lambda_w: 1.0}, retriever: {kind: visual}}
  - {name: ricl-r-visual, grounding: {kind: ricl, lambda_w: 0.2}, retriever: {kind: visual}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-g, grounding: {kind: ricl, lambda_w: 1.0}}                                  # appendix E
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  # reference: the nearest retrieved chunk executed as it is, no head (how far copying gets)
  - {name: replay, grounding: {kind: replay}}
  # ablation row, off in the main table (appendix E footnote: smaller Euler updates); it differs from
  # ra-vla only in a sampling option, so fit-policy copies ra-vla's head instead of training another
  # - {name: ra-vla-v0.5, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}, velocity_scale: 0.5}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# one torch thread per process: two threads on this 2-core machine spin and run several times slower
pretrain: {steps: 2000, batch_size: 32, threads: 1}
fit_retriever: {steps: 600, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 2000, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 20
  replan_every: 8
  workers: 2
  sctx_samples: 1000
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

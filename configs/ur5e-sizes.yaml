# Paper table 4 on the UR5e twin: buffer size N = 1..4 and retrieval size K = 1..4 for RA-VLA,
# on the held-out group `heldout` (the paper's four) trained on the extra training tasks.
#
# K: the four ra-vla-k* methods of one run share every stage before fit-policy. N: one store per
# N (the buffer is part of what a store holds), then the table:
#
#   for n in 1 2 3 4; do
#     ravla compose configs/ur5e-sizes.yaml -o name=ur5e-sizes-n$n -o context.demos_per_task=$n
#   done
#   ravla report sizes stores/ur5e-sizes-n1 stores/ur5e-sizes-n2 stores/ur5e-sizes-n3 stores/ur5e-sizes-n4
#
# The N row reads ra-vla-k1 of each store, the K row the ra-vla-k* methods of the first store given.
name: ur5e-sizes-n4
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [train-extra]
  held_out: [heldout]
source: {kind: scripted, demos_per_task: 30}
context: {demos_per_task: 4}                 # N (table 4's first row)
segments: {horizon: 16, stride: 4}
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 512, heads: 8, layers: 2, intermediate: 1024, tau: 0.01}
index: {kind: exact}
methods:                                     # K (table 4's second row); assignment table of appendix B
  - {name: ra-vla-k1, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  - {name: ra-vla-k2, grounding: {kind: pairwise, k: 2}, adherence: {weight: 0.1, margin: 0.01}}
  - {name: ra-vla-k3, grounding: {kind: pairwise, k: 3}, adherence: {weight: 0.1, margin: 0.01}}
  - {name: ra-vla-k4, grounding: {kind: pairwise, k: 4}, adherence: {weight: 0.1, margin: 0.01}}
head: {layers: 16, hidden: 256, heads: 8, horizon: 16, denoising_steps: 4}
pretrain: {steps: 2000, batch_size: 64}
fit_retriever: {steps: 1000, batch_size: 256, lr: 1.0e-4}
fit_policy: {steps: 2000, batch_size: 64, lr: 1.0e-4}
evaluate:
  trials_per_task: 12
  replan_every: 8
  workers: 2
  sctx_samples: 1000

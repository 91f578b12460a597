# Paper tables 1 and 3 on the UR5e twin with the paper's frozen backbone f_φ: EfficientNet-Lite0
# (ImageNet weights) beside MiniLM, nothing of it trained, its features computed once and cached;
# only the action head, the prompt encoder and the retriever are trained. Trained on the twin's
# eight extra training tasks (group `train-extra`), the paper's four held out (`heldout`), N = 4
# context demonstrations per held-out task; two training tasks also evaluated in distribution.
# Collection and pretrain are those of configs/ur5e-frozen-sizing.yaml (the vanilla VLA sized on
# four of the training tasks), so the two differ from fit-retriever on.
#
#   ravla compose configs/ur5e-frozen-table1.yaml
#
# Every method and reference on the same seeds, 20 trials per task. Table 3 is the rows ra-vla,
# ra-vla-no-adhere (RA-VLA without L_adhere) and ra-vla-sample (the hinge taken per sample).
name: ur5e-frozen-table1
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [train-extra]
  in_distribution: [open-drawer, press-button]
  held_out: [heldout]
source: {kind: scripted, demos_per_task: 30}
context: {demos_per_task: 4}                 # N = 4 for the UR5e (sec. 4.1)
segments: {horizon: 16, stride: 4}           # h = 16, s = 4 (sec. 4.1, appendix E)
backbone: {kind: efficientnet-lite0}         # frozen, ImageNet-pretrained, features cached once
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256, tau: 0.01}  # tau: appendix E
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-g, grounding: {kind: ricl, lambda_w: 1.0}}                                  # appendix E
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}  # appendix E
  - {name: ra-vla-no-adhere, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.0, margin: 0.01}}  # table 3
  # table 3 ablation: the hinge max(0, m − (L_irrel − L_rel)) per sample, then averaged
  - {name: ra-vla-sample, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01, hinge: sample}}
  # reference: the nearest retrieved chunk executed as it is, no head (how far copying gets)
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# one torch thread per process: two threads on this 2-core machine spin and run several times slower
pretrain: {steps: 4000, batch_size: 32, threads: 1}
fit_retriever: {steps: 300, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 1000, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 20
  replan_every: 8
  workers: 1
  sctx_samples: 500
  latency_runs: 10
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

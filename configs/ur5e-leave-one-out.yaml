# Paper table 2 on the UR5e twin: the leave-one-out protocol over the paper's four real-world
# tasks. Each fold holds one of the four out and trains on the other three plus the twin's eight
# extra training tasks (they stand in for the paper's auxiliary LIBERO data); the held-out task's
# buffer holds N = 4 demonstrations; 20 trials per task and method with the same seeds for every
# method; vanilla, RAEA, RICL-R and RA-VLA, all with the action-aware retriever (sec. 4.1,
# table 2), and the replay reference. One pick task the fold trains on is also evaluated in
# distribution (stack-box, or throw-trash in the stack-box fold): it says whether the policy learnt
# to grasp at all, so a held-out zero can be told from a policy that learnt nothing.
#
# The training sizes are #14's sized CPU configuration (configs/ur5e-sized.yaml): the backbone is
# pretrained for 4000 steps on every frame with images shifted by up to 4 pixels.
#
# This file is the stack-box fold. All four folds, then one table:
#
#   ravla compose configs/ur5e-leave-one-out.yaml
#   for t in throw-trash close-drawer press-pedal; do
#     ravla compose configs/ur5e-leave-one-out.yaml -o name=ur5e-loo-$t \
#       -o "tasks.train=[loo-$t-train]" -o "tasks.held_out=[loo-$t-heldout]" \
#       -o "tasks.in_distribution=[stack-box]"
#   done
#   ravla report merge stores/ur5e-loo-stack-box stores/ur5e-loo-throw-trash \
#     stores/ur5e-loo-close-drawer stores/ur5e-loo-press-pedal --out docs/results/ur5e-table2 --name ur5e-table2
#
# A fold took about 102 minutes (6133 s, 6150 s) on one core of this 2-core CPU machine (two folds
# side by side, `-o evaluate.workers=1` each); the model is the tiny backbone, not GR00T N1.5. At
# this size the policy does not learn the pick tasks even in distribution (0/20; docs/results,
# "Table 2 at the sized configuration"): it never learns the approach to the object. Trained on one
# pick task, it took 240 demonstrations and 6000 steps with `pretrain.schedule: cosine` and
# `pretrain.ema: 0.999` to solve it in 8/20; the same per task on the paper's three training tasks
# alone (`-o "tasks.train=[...the other three...]" -o source.demos_per_task=240 -o
# pretrain.steps=6000 ...`, about 87 minutes a fold) still learns no pick (docs/results, "Table 2 at
# the pick's size"); 18 000 steps, the single-task recipe's passes per frame, learns them
# (`-o pretrain.steps=18000 -o pretrain.checkpoint_every=500`, resumable across sessions; vanilla
# 54/80 on the picks in distribution over two folds, about 2 h of pretrain a fold on one core;
# docs/results, "Table 2 at 18 000 pretrain steps"; all four folds at that size, vanilla 123/160 in
# distribution: "Table 2, all four folds at 18 000 pretrain steps"). On a GPU machine use appendix E's sizes:
# retriever hidden 512 / heads 8 / intermediate 1024, head layers 16 / hidden 256 / heads 8,
# pretrain and fit_policy 2000 steps at batch 64, fit_retriever 1000 at batch 256.
name: ur5e-loo-stack-box
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 96}
tasks:
  train: [loo-stack-box-train]               # the other three of the four + the extra training tasks
  in_distribution: [throw-trash]             # a pick task of this fold's training set
  held_out: [loo-stack-box-heldout]
source: {kind: scripted, demos_per_task: 30}  # 30 demonstrations per task, as the paper's UR5e data
context: {demos_per_task: 4}                 # N = 4 for the UR5e (sec. 4.1)
segments: {horizon: 16, stride: 4}           # h = 16, s = 4 (sec. 4.1, appendix E)
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256, tau: 0.01}  # tau: appendix E
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}  # appendix E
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
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

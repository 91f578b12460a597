# Paper table 1 on LIBERO, held-out suite libero_goal: train on the other three suites, hold this
# one out; its tasks enter only the evaluation buffer, 3 demonstrations per held-out task; evaluation
# on LIBERO's own fixed init states (eval trial i = upstream init state i, as upstream's evaluation).
#
#   ravla compose configs/libero-goal-heldout.yaml                              # 50 trials: GPU machine
#   ravla compose configs/libero-goal-heldout.yaml -o evaluate.trials_per_task=5  # a CPU check
#
# Needs the LIBERO plugin (docs/embodiments/libero.md, "Install"). Demonstrations come from the
# plugin's privileged-state scripted experts (failed rollouts are discarded); with the upstream
# human demonstrations on disk, use `source: {kind: libero-hdf5, ...}` instead. Rendering on CPU is a
# few steps/s with two 128x128 cameras (evaluation renders only the observed step of each chunk):
# the 5-trial check is 6302 s of stages (1 h 45 min) on 2 cores (docs/results/README.md, 2026-12-23); every
# stage resumes where it stopped when it runs again (collect per task, the training loops with
# -o pretrain.checkpoint_every=250 -o fit_policy.checkpoint_every=250, evaluate per method). 50 trials
# and appendix E's sizes are GPU-machine work.
name: libero-goal-heldout
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: libero, image_size: 128, cameras: [agentview, wrist]}   # LIBERO's 128x128 renders
tasks:
  train: [libero_spatial, libero_object, libero_10]
  held_out: [libero_goal]
  # two training tasks also rolled out in distribution (with 3 context demonstrations of their own):
  # what the CPU-sized policy learnt at all, so that a held-out table at 0 says whether it measures anything
  in_distribution:
    - libero_object.pick_up_the_ketchup_and_place_it_in_the_basket
    - libero_spatial.pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate
source: {kind: libero-scripted, demos_per_task: 2}   # 30 tasks x 2 rendered demos: the CPU-sized set (20 on a GPU machine)
collect: {workers: 2}                        # two tasks' demonstrations rendered at once
context: {demos_per_task: 3}                 # three demonstrations per held-out task (table 1)
segments: {horizon: 16, stride: 4}           # h = 16, s = 4 (sec. 4.1, appendix E)
backbone: {kind: tiny}
# Model sizes as configs/ur5e-table1.yaml, fewer training steps (CPU-sized, to fit a session; appendix E's on a GPU machine:
# retriever hidden 512 / heads 8 / intermediate 1024, head 16 x 256 / 8 heads, batch 64 / 256, 20 demos).
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 512, tau: 0.01}  # tau: appendix E
index: {kind: exact}
methods:                                     # the comparison matrix of the paper's table 1
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-g, grounding: {kind: ricl, lambda_w: 1.0}}                                  # appendix E
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}  # appendix E
  # reference: the nearest retrieved chunk executed as it is, no head (how far copying gets)
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# the backbone on every frame with images shifted by up to 4 px, as configs/ur5e-sized.yaml (the UR5e sizing
# runs in docs/results/README.md: 0.575 -> 0.825 in distribution at the same steps)
pretrain: {steps: 4000, batch_size: 32, threads: 1, stride: 1, shift: 4}
fit_retriever: {steps: 400, batch_size: 128, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 1000, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 50                        # 50 trials per task on LIBERO (sec. 4.1)
  replan_every: 8
  video_stride: 8                            # a frame per chunk: the other steps are not rendered (step_blind)
  workers: 2
  short_context: skip                        # a task whose expert gave < 3 demonstrations is left out, and listed
  sctx_samples: 1000                         # table 3

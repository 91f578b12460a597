# Paper table 1 on LIBERO, cut to what the CPU-sized policy can learn inside one session on a
# 2-core machine. This is a change of protocol, not the paper's table: the paper trains on three
# suites and holds the fourth out; here the policy trains on two tasks, sized until vanilla solves
# them (24 demonstrations each, 6000 steps: 32/40 in distribution, docs/results/README.md,
# "LIBERO sizing"), and three tasks are held out: one from each training task's suite (same scene
# and skill, another bowl or object) and one from libero_goal (another scene). Held-out tasks enter
# only the evaluation buffer, 3 demonstrations each; the training tasks are also rolled out in
# distribution with 3 context demonstrations of their own. LIBERO's fixed init states, 20 trials
# per task and method.
#
#   ravla compose configs/libero-sized-heldout.yaml     # about 1.5-2 h on 2 cores from scratch
#
# Needs the LIBERO plugin (docs/embodiments/libero.md, "Install"). Every stage resumes where it
# stopped when the same command runs again.
name: libero-sized-heldout
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: libero, image_size: 128, cameras: [agentview, wrist]}
tasks:
  train:
    - libero_object.pick_up_the_ketchup_and_place_it_in_the_basket
    - libero_spatial.pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate
  held_out:
    - libero_spatial.pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate  # another bowl
    - libero_object.pick_up_the_tomato_sauce_and_place_it_in_the_basket                    # another object
    - libero_goal.turn_on_the_stove                                                         # another scene
  in_distribution:
    - libero_object.pick_up_the_ketchup_and_place_it_in_the_basket
    - libero_spatial.pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate
source: {kind: libero-scripted, demos_per_task: 24}   # the sizing run's count
collect: {workers: 2}
context: {demos_per_task: 3}                 # three demonstrations per held-out task (table 1)
segments: {horizon: 16, stride: 4}           # h = 16, s = 4 (sec. 4.1, appendix E)
backbone: {kind: tiny}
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
# the sizing run's pretrain: every frame, images shifted by up to 4 px, 6000 steps
pretrain: {steps: 6000, batch_size: 32, threads: 2, stride: 1, shift: 4, checkpoint_every: 250}
fit_retriever: {steps: 400, batch_size: 128, lr: 1.0e-4, threads: 2}
fit_policy: {steps: 1000, batch_size: 32, lr: 1.0e-4, threads: 2, checkpoint_every: 250}
evaluate:
  trials_per_task: 20
  replan_every: 8
  video_stride: 8                            # a frame per chunk: the other steps are not rendered (step_blind)
  workers: 2
  short_context: skip                        # a task whose expert gave < 3 demonstrations is left out, and listed
  sctx_samples: 1000                         # table 3

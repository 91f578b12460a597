# The whole pipeline at small size on the UR5e twin: three training tasks, one held-out task
# (press-pedal, one of the paper's four; press-button shares its motion), a few demos and trials.
# About 2 minutes of stages on an idle 2-core CPU machine, 5 with the install
# (docs/benchmarks/quickstart.md); ends with the results table printed. The training steps are cut to
# what a first look needs, so the policies it trains are far from trained: the references beside them
# (expert, random, replay) show what the task allows, what chance reaches and how far copying the
# retrieved chunks gets. On press-pedal chance reaches nothing (random 0/50 on the evaluation seeds).
#
#   ravla compose configs/quickstart.yaml
#
# Outputs under stores/quickstart/ (report in stores/quickstart/report/report.md). The numbers at
# this size say that the pipeline runs, not how the methods rank: see ur5e-leave-one-out.yaml.
name: quickstart
seed: 0
store: {kind: zarr, root: stores}
embodiment: {kind: ur5e, backend: sim, image_size: 64}      # the tiny backbone resizes to 64 px anyway
tasks:
  train: [open-drawer, press-button, push-to-mark]
  held_out: [press-pedal]
# precheck off: the experts succeed on every seed of these tasks, so a physics-only rehearsal of each
# demonstration before it is rendered would only double the simulation
source: {kind: scripted, demos_per_task: 5, precheck: false}
context: {demos_per_task: 4}                 # N = 4 as the paper's UR5e table
segments: {horizon: 16, stride: 4}
backbone: {kind: tiny}
retriever: {kind: action-aware, hidden: 128, heads: 4, layers: 2, intermediate: 256}
index: {kind: exact}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}
  # prior (methods[i].prior): RA-VLA starts at the retrieved mean chunk, no noise; the others at N(0, I)
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  # reference: the nearest retrieved chunk executed as it is, no head (how far copying gets)
  - {name: replay, grounding: {kind: replay}}
head: {layers: 4, hidden: 128, heads: 4, horizon: 16, denoising_steps: 4}
# one torch thread: on a busy 2-core machine two threads made a pretrain step 4-5x slower (spinning)
pretrain: {steps: 80, batch_size: 32, threads: 1}
fit_retriever: {steps: 40, batch_size: 64, lr: 1.0e-4, threads: 1}
fit_policy: {steps: 50, batch_size: 32, lr: 1.0e-4, threads: 1}
evaluate:
  trials_per_task: 6
  replan_every: 8
  max_steps: 160                           # the expert presses the pedal in 76-130 steps (50 seeds)
  workers: 2                               # rollouts in two processes, one per core
  sctx_samples: 100
  latency_runs: 5
  latency_ks: [1, 4]
  video_stride: 4                          # every 4th control step in the rollout GIFs (the GIFs were most of report)
  expert_reference: true
  random_reference: true                   # uniformly random actions: what chance reaches on these tasks

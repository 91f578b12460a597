# Paper table 1 on LIBERO at the paper's sizes, for a GPU machine: libero_goal held out, trained on
# the other three suites, appendix E's model and training sizes, a frozen pretrained VLM as the
# backbone (the `vlm` kind: SmolVLM2 here; GR00T N1.5 reads its 3B VLM the same way), bf16, 20
# demonstrations per training task, 50 trials per held-out task on LIBERO's fixed init states.
#
#   huggingface-cli download HuggingFaceTB/SmolVLM2-500M-Video-Instruct --local-dir /models/SmolVLM2-500M   # once
#   ravla compose configs/libero-gpu.yaml                                         # one GPU
#   torchrun --standalone --nproc-per-node 8 -m ravla compose configs/libero-gpu.yaml   # one node, 8 GPUs
#
# Needs the LIBERO plugin (docs/embodiments/libero.md) and the weights on disk (nothing is
# downloaded at run time). docs/scale.md has the multi-node and Ray variants.
name: libero-gpu
seed: 0
device: auto                                 # CUDA when present
precision: bf16
store: {kind: zarr, root: stores}
embodiment: {kind: libero, image_size: 128, cameras: [agentview, wrist]}
tasks:
  train: [libero_spatial, libero_object, libero_10]
  held_out: [libero_goal]
source: {kind: libero-scripted, demos_per_task: 20}
collect: {workers: 8}
context: {demos_per_task: 3}                 # three demonstrations per held-out task (table 1)
segments: {horizon: 16, stride: 4}           # appendix B / E
backbone: {kind: vlm, model: /models/SmolVLM2-500M, text_tokens: 32}   # its middle LM layer as H_t
retriever: {kind: action-aware, hidden: 512, heads: 8, layers: 2, intermediate: 1024, tau: 0.01}  # appendix E
index: {kind: faiss, type: flat, device: cuda}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: raea, grounding: {kind: concat, k: 1}}
  - {name: ricl-g, grounding: {kind: ricl, lambda_w: 1.0}}                                  # appendix E
  - {name: ricl-r, grounding: {kind: ricl, lambda_w: 0.2}}                                  # appendix E
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}  # appendix E
  - {name: replay, grounding: {kind: replay}}
head: {layers: 16, hidden: 256, heads: 8, horizon: 16, denoising_steps: 4}   # GR00T N1.5's DiT, appendix E
pretrain: {steps: 2000, batch_size: 64, threads: 4}
fit_retriever: {steps: 1000, batch_size: 256, lr: 1.0e-4, threads: 4}
fit_policy: {steps: 2000, batch_size: 64, lr: 1.0e-4, threads: 4}
evaluate:
  trials_per_task: 50                        # sec. 4.1
  replan_every: 8
  video_stride: 8
  workers: 8
  short_context: skip
  sctx_samples: 1000

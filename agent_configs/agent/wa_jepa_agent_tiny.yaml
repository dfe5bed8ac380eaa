# CPU-sized WA-JEPA: the toy configuration of `wajepa study` (docs/study.md), for a first run on a synthetic
# world (`wajepa make-world --scenarios vision`): tiny ViT, tiny predictor, 32x64 images (2x4 tokens per camera
# frame), learning rates for training from scratch on a CPU (the paper's are for fine-tuning Meta's weights), and a
# cosine over the study's Stage-2 budget: 12000 optimiser steps of batch 16 (`dataloader.params.batch_size=16`),
# 36 passes over the study world's 5292 training scenes. On another world, set total_steps to epochs x batches per epoch.
# Unlike the paper's recipe, it regresses the future latents (below).
defaults:
  - wa_jepa_agent
  - _self_

config:
  encoder_arch: vit_tiny
  activation_checkpointing: false
  image_size: [32, 64]
  predictor_width: 64
  predictor_depth: 2
  predictor_heads: 4
  lr_encoder: 1.0e-3
  lr_scene_projector: 3.0e-3
  lr_predictor: 3.0e-3
  warmup_steps: 50
  total_steps: 12000
  ema_momentum_start: 0.99
  ema_momentum_end: 0.99
  autocast_dtype: null
  # regression for the future latents, not the paper's flow: at this size it learns more from its cameras and is
  # the best planner in NAVSIM's scorer (docs/study.md, "The cameras under regression"); `wajepa study` keeps the
  # paper's flow for its `wajepa` planner
  future_objective: regression

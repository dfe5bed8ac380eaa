# CPU-sized Stage 1 for the synthetic world (`wajepa make-world`): the Stage 1 of `wajepa study` (docs/study.md):
# tiny ViT, 32x64 images, batch 16, learning rates for training from scratch, 2000 steps, and the future latents
# regressed, as the study's `regression` variant does (the study's own `wajepa` keeps the paper's flow).
defaults:
  - pretrain
  - _self_

output_dir: ./runs/pretrain_tiny
data:
  split: mini
  image_size: [32, 64]
  val_fraction: 0.25
  batch_size: 16
  num_workers: 0
model:
  encoder_arch: vit_tiny
  activation_checkpointing: false
  predictor_width: 64
  predictor_depth: 2
  predictor_heads: 4
  ema_momentum_start: 0.99
  ema_momentum_end: 0.99
  future_objective: regression  # as wa_jepa_agent_tiny's (docs/study.md, "The cameras under regression")
optim:
  lr_encoder: 1.0e-3
  lr_scene_projector: 3.0e-3
  lr_predictor: 3.0e-3
  warmup_steps: 20
  total_steps: 2000
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 2000
  log_every_n_steps: 10

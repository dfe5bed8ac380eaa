# CPU-sized WA-JEPA for smoke runs on the synthetic world (tiny ViT, tiny predictor, 64x128 images).
defaults:
  - wa_jepa_agent
  - _self_

config:
  encoder_arch: vit_tiny
  activation_checkpointing: false
  image_size: [64, 128]
  predictor_width: 64
  predictor_depth: 2
  predictor_heads: 4
  lr_encoder: 1.0e-4
  lr_scene_projector: 3.0e-4
  lr_predictor: 3.0e-4
  warmup_steps: 20
  total_steps: 2000
  ema_momentum_start: 0.99
  ema_momentum_end: 0.99
  autocast_dtype: null

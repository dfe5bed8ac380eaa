# Stage 1 of WA-JEPA: hybrid (Full-mask + Patch-mask) future-masked latent flow matching on
# multi-view OpenScene/nuPlan clips. Paper: 64 GPUs x batch 4, AdamW, bf16, DeepSpeed ZeRO-2.
seed: 0
output_dir: ./runs/pretrain_stage1
resume: null                     # a .ckpt to resume from (exact: same losses as uninterrupted)

data:
  root: ???                      # $OPENSCENE_DATA_ROOT (navsim_logs/ and sensor_blobs/ below it)
  split: trainval
  cameras: null                  # null: MODEL_CAMERA_ORDER (navsim_wajepa/vehicle.py), in model order; must equal Stage 2's
  history_frames: 4
  future_frames: 8
  image_size: [256, 512]
  frame_interval: 1
  val_fraction: 0.02             # share of logs held out for validation (by log name)
  batch_size: 4                  # per GPU
  num_workers: 8
  max_logs: null
  max_skipped_fraction: 0.05     # more skipped clip windows (missing images, frame gaps) than this is an error

model:
  encoder_arch: vit_large
  activation_checkpointing: true
  predictor_width: 768
  predictor_depth: 12
  predictor_heads: 12
  causal_context: false          # full joint attention (paper); true: causal context (must match Stage 2)
  blind: false                   # study control: constant grey images (no visual information)
  future_objective: flow         # flow | regression
  time_sampling: logit_normal
  time_mean: 0.0
  time_std: 1.0
  ema_momentum_start: 0.99925
  ema_momentum_end: 0.99925
  masking:
    strategy: hybrid             # hybrid | full | patch   (ablation table b)
    full_probability: 0.5

init:
  encoder_checkpoint: null       # Meta's vitl.pt or a Hugging Face facebook/vjepa2-vitl-fpc64-256 folder
  encoder_checkpoint_key: encoder

optim:
  lr_encoder: 1.0e-5
  lr_scene_projector: 1.0e-4
  lr_predictor: 1.5e-4
  weight_decay: 0.04
  warmup_steps: 2000
  total_steps: 100000
  min_lr_ratio: 0.01

trainer:
  accelerator: auto
  devices: auto
  num_nodes: 1
  strategy: auto                 # ddp | deepspeed_stage_2 on clusters
  precision: bf16-mixed
  max_steps: 100000
  max_epochs: -1
  log_every_n_steps: 20
  gradient_clip_val: 1.0
  accumulate_grad_batches: 1
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  enable_progress_bar: true
  enable_model_summary: true

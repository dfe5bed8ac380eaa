# WA-JEPA, the paper's recipe: V-JEPA 2 ViT-L/16 encoder, 4 cameras x 4 history frames at
# 256x512, MMDiT joint future-action flow predictor, 4 Euler steps.
# Every field of `config` is documented in navsim_wajepa/agent/config.py (agent fields) and
# navsim_wajepa/model/wajepa.py (WAJEPAConfig, the model fields it inherits); this file restates the
# defaults (a test keeps them equal), and every other preset sets only what it changes.
_target_: navsim_wajepa.agent.agent.WAJEPAAgent
_convert_: 'all'

trajectory_sampling:
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: 'all'
  time_horizon: 4
  interval_length: 0.5

checkpoint_path: null

config:
  _target_: navsim_wajepa.agent.config.WAJEPAAgentConfig
  _convert_: 'all'
  encoder_arch: vit_large
  activation_checkpointing: true
  blind: false                  # study control: true replaces every image by constant grey (wa_jepa_agent_blind)
  cameras: null                 # null: MODEL_CAMERA_ORDER (navsim_wajepa/vehicle.py) = [cam_l0, cam_f0, cam_r0, cam_b0], in model order
  history_frames: 4
  future_frames: 8
  image_size: [256, 512]
  predictor_width: 768
  predictor_depth: 12
  predictor_heads: 12
  causal_context: false         # false: full joint attention, the paper's MMDiT (true: causal context, wa_jepa_agent_causal)
  future_objective: flow        # flow | regression | none   (ablation table c)
  stage2_design: joint          # joint | cascaded            (ablation table c)
  num_sampling_steps: 4
  lambda_future: 1.0
  lambda_act: 1.0
  action_conditioning: tokens+modulation   # tokens+modulation | tokens: how ego state and history reach the action stream
  ema_momentum_start: 0.99925    # constant, as V-JEPA 2 (a linear schedule when the two differ)
  ema_momentum_end: 0.99925
  # Initialisation: a Stage-1 checkpoint (paper default) or, without one, V-JEPA 2 weights.
  stage1_checkpoint: null
  encoder_checkpoint: null      # e.g. /path/to/vitl.pt (Meta) or a facebook/vjepa2-vitl-fpc64-256 folder
  encoder_checkpoint_key: encoder
  # Trajectory normalisation: replace with `wajepa action-stats --logs $OPENSCENE_DATA_ROOT/navsim_logs/trainval`.
  action_mean: [0.0, 0.0, 0.0]
  action_std: [10.0, 2.0, 0.2]
  camera_cache: uint8           # uint8 | jpeg (about 7x smaller training caches)
  jpeg_quality: 90
  lr_encoder: 1.0e-5
  lr_scene_projector: 1.0e-4
  lr_predictor: 1.5e-4
  weight_decay: 0.04
  warmup_steps: 1000
  total_steps: 100000
  seed: 0
  eval_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  autocast_dtype: bfloat16

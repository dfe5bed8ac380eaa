# Ablation (b), row 1: no Stage-1 pre-training; the encoder starts from the released V-JEPA 2 weights (set encoder_checkpoint).
defaults:
  - wa_jepa_agent
  - _self_

config:
  stage1_checkpoint: null
  encoder_checkpoint: ???

# Ablation (b), row 1: no Stage-1 pre-training; the encoder starts from the released V-JEPA 2 weights (set encoder_checkpoint).
defaults:
  - wa_jepa_agent
  - _self_

config:
  encoder_checkpoint: ???       # required; stage1_checkpoint stays null (the default)

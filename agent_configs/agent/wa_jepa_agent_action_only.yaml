# Ablation (c), row 1: cascaded action-only Stage 2 (actions attend to the history latents; no future prediction).
defaults:
  - wa_jepa_agent
  - _self_

config:
  stage2_design: cascaded
  future_objective: none

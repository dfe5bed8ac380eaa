# Ablation (c), row 4: joint predictor with direct regression of the future latents instead of flow matching.
defaults:
  - wa_jepa_agent
  - _self_

config:
  future_objective: regression

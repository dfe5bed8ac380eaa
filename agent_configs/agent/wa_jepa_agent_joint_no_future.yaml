# Ablation (c), row 3: joint predictor without future-latent supervision.
defaults:
  - wa_jepa_agent
  - _self_

config:
  future_objective: none

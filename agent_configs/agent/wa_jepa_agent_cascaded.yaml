# Ablation (c), row 2: cascaded; a separate flow future predictor whose predicted latents the action stream attends to.
defaults:
  - wa_jepa_agent
  - _self_

config:
  stage2_design: cascaded       # future_objective stays flow (the default)

# Speed variant: causal context. The context stream attends only to itself and is not modulated by the
# flow time, so its keys/values are computed once per scene and reused over every sampling step and seed
# (the default, the paper's MMDiT design, has the context attend jointly with the future and action tokens).
defaults:
  - wa_jepa_agent
  - _self_

config:
  causal_context: true

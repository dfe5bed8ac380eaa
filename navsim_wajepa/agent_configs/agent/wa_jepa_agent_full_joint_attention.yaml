# Design ablation: full joint attention (context also attends to future/action tokens; no context KV reuse).
defaults:
  - wa_jepa_agent
  - _self_

config:
  causal_context: false

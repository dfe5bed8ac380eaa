# Study control (not a paper setting): every camera image is replaced by a constant grey, at training and
# at test, so the agent has only the ego state and the history poses: an ego-status planner with WA-JEPA's
# architecture and recipe. `wajepa study` compares it with the seeing agent.
defaults:
  - wa_jepa_agent
  - _self_

config:
  blind: true

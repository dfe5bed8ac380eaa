# Ablation (a): the DINOv3 image encoder in place of V-JEPA 2, trained directly in Stage 2 (no Stage 1).
# Set encoder_checkpoint to a local copy of its Hugging Face release (e.g. facebook/dinov3-vitl16-pretrain-lvd1689m);
# its config.json defines the encoder. Needs transformers >= 4.56: pip install -e ".[encoders]".
defaults:
  - wa_jepa_agent
  - _self_

config:
  encoder_family: dinov3
  encoder_checkpoint: ???       # required; stage1_checkpoint stays null (the default)

"""Hydra configs of the Stage-1 pre-training entry point (`wajepa pretrain`)."""

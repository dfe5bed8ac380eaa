"""Stage-1 pre-training: Lightning module and data module."""

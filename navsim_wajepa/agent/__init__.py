"""The NAVSIM agent: thin glue from NAVSIM types to model tensors."""

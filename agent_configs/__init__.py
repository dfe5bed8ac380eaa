"""Hydra search path for NAVSIM: ``agent=wa_jepa_agent`` resolves to these configs."""

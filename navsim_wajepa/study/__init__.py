"""``wajepa study``: a toy-scale study of whether WA-JEPA learns to drive from its cameras and whether
the paper's directional claims show (``protocol.py`` fixes what is compared, ``run.py`` trains and
evaluates, ``metrics.py`` and ``report.py`` aggregate and write, ``pdms.py`` scores with NAVSIM)."""

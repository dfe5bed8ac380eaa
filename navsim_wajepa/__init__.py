"""WA-JEPA: a V-JEPA 2 based world-action model for end-to-end driving, as a NAVSIM agent plugin.

The NAVSIM / nuPlan devkits are optional at import time: ``navsim_wajepa.devkit`` re-exports
the real classes when they are installed and provides same-named stand-ins otherwise.
"""

__version__ = "0.1.0"

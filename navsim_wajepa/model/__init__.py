"""Model code: pure torch + einops. Nothing below this package imports the NAVSIM devkit."""

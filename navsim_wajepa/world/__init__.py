"""The synthetic driving world (moving here from ``navsim_wajepa/data/``)."""

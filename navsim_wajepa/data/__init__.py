"""OpenScene-format reading and camera preprocessing (the synthetic world is ``navsim_wajepa.world``)."""

"""OpenScene-format reading, camera preprocessing and the synthetic driving world."""

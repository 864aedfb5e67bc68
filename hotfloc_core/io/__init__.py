"""hotfloc_core.io."""

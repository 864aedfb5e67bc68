"""hotfloc_core.sim."""

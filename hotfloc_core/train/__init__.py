"""hotfloc_core.train."""

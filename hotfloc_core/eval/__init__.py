"""hotfloc_core.eval."""

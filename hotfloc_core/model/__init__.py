"""hotfloc_core.model."""

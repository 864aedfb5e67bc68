"""hotfloc_core.rerank."""

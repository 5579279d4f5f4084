"""Fusion of semantic VLM tokens with spatial tokens (cross-attention and baselines)."""

"""G3T: the Geometry-Guided Gated Transformer (cross-view alignment, gating, refinement)."""

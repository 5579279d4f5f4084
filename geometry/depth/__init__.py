"""Depth probing: the DPT dense-prediction head and the standard depth metrics."""

from geometry.depth.dpt import DPTHead
from geometry.depth.metrics import METRICS, DepthMetrics, align_depth, depth_metrics

__all__ = ["METRICS", "DPTHead", "DepthMetrics", "align_depth", "depth_metrics"]

"""Evaluation metrics of the paper (Sec. 4): shapes (CD, F1 after CPD), clusters, cameras."""

from miner_core.metrics.cameras import RotationAlignment, rotation_errors, silhouette_iou
from miner_core.metrics.clustering import ClusteringScores, clustering_scores, purity
from miner_core.metrics.pointcloud import PointCloudMetrics, point_metrics, sample_surface
from miner_core.metrics.shape import ShapeMetrics, evaluate_shape

__all__ = [
    "ClusteringScores",
    "PointCloudMetrics",
    "RotationAlignment",
    "ShapeMetrics",
    "clustering_scores",
    "evaluate_shape",
    "point_metrics",
    "purity",
    "rotation_errors",
    "sample_surface",
    "silhouette_iou",
]

"""Point cloud filtering as the paper does it (Sec. 3.3): a sin(theta) score, then outlier removal.

- :mod:`~vilma_opt.filtering.sin_score`: step one, the cumulative sin(theta) score (whole cloud or
  chunk by chunk);
- :mod:`~vilma_opt.filtering.outliers`: step two, the statistical outlier rule on a cloud in
  memory, by the exact k-d tree (:mod:`~vilma_opt.filtering.knn`), the scan grid
  (:mod:`~vilma_opt.filtering.grid`) or Open3D's own rule;
- :mod:`~vilma_opt.filtering.tiled`: step two for clouds larger than memory, spilled to disk in
  tiles (:mod:`~vilma_opt.filtering.tiles`), with exactly the untiled decisions (exact distances
  and exact moments, :mod:`~vilma_opt.filtering.moments`);
- :mod:`~vilma_opt.filtering.stage`: both steps as configured, on a cloud in memory
  (:func:`filter_cloud`) or as a streaming stage (:func:`outlier_stage`).
"""

from .grid import knn_distance_stats_grid
from .knn import knn_distance_stats_kdtree
from .outliers import (
    OutlierResult,
    TiledOutlierResult,
    paper_outlier_rule,
    statistical_outlier_filter,
    tiled_statistical_outlier_filter,
)
from .sin_score import SinThetaStream, sin_theta_filter
from .stage import FilteredCloud, InMemoryOutlier, OutlierStage, filter_cloud, outlier_stage
from .tiled import TiledOutlierFilter
from .tiles import TiledOutlierStats, TiledTile

__all__ = [
    "FilteredCloud",
    "InMemoryOutlier",
    "OutlierResult",
    "OutlierStage",
    "SinThetaStream",
    "TiledOutlierFilter",
    "TiledOutlierResult",
    "TiledOutlierStats",
    "TiledTile",
    "filter_cloud",
    "knn_distance_stats_grid",
    "knn_distance_stats_kdtree",
    "outlier_stage",
    "paper_outlier_rule",
    "sin_theta_filter",
    "statistical_outlier_filter",
    "tiled_statistical_outlier_filter",
]

"""Cross-view association of 2D detections into people (paper Sec. 3.2), per frame and online."""

from streamcap.association.appearance import (
    DescriptorExtractor,
    PartColorHistogram,
    appearance_similarity,
    cosine_distance,
    part_distance,
)
from streamcap.association.associator import Association, AssociationConfig, Associator, TrackPrediction
from streamcap.association.matching import cluster_views, gated_assignment, per_view_assignment, reference_view_matching

__all__ = [
    "Association", "AssociationConfig", "Associator", "DescriptorExtractor", "PartColorHistogram", "TrackPrediction",
    "appearance_similarity", "cosine_distance", "cluster_views", "gated_assignment", "per_view_assignment", "part_distance", "reference_view_matching",
]

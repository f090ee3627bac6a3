"""Estimators used by the objectives: k-NN state entropy and KL (chapter 6)."""

from torchrl_safe.estimators.knn import (
    KNNEntropyEstimator,
    KNNGraph,
    knn_entropy,
    knn_graph,
    knn_kl,
    select_features,
    trajectory_importance_weights,
)

__all__ = [
    "KNNEntropyEstimator",
    "KNNGraph",
    "knn_entropy",
    "knn_graph",
    "knn_kl",
    "select_features",
    "trajectory_importance_weights",
]

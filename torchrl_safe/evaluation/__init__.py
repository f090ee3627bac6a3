"""Evaluation: episode metrics, transfer metrics (section 5.2.2) and figures."""

from torchrl_safe.evaluation.transfer import TransferMetrics, plot_training_curves, transfer_metrics

__all__ = ["TransferMetrics", "plot_training_curves", "transfer_metrics"]

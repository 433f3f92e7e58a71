"""Evaluation: the paper's depth, normal and disparity metrics (``metrics``), a model scored on
a data set (``evaluator``), and point clouds scored against a true one (``cloud_metrics``)."""
from nassd.evaluation.evaluator import EvalReport, evaluate_model
from nassd.evaluation.metrics import MetricAggregator, depth_metrics, normal_metrics

__all__ = ["EvalReport", "MetricAggregator", "depth_metrics", "evaluate_model", "normal_metrics"]

"""Figures, drawn with matplotlib: depth, normal, error and probability maps (``figures``),
the network's insides (``inside``: ``nassd viz``), benchmark and training plots (``plots``) and
point-cloud previews (``cloud_preview``)."""
from nassd.pictures.figures import map_figure, prediction_figure, save_figure, summary_figure

__all__ = ["map_figure", "prediction_figure", "save_figure", "summary_figure"]

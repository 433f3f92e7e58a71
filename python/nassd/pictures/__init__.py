"""Figures, drawn with matplotlib: depth, normal, error and probability maps (``figures``),
the network's insides (``inside``: ``nassd viz``), benchmark and training plots (``plots``) and
point-cloud previews (``cloud_preview``). What the commands need before drawing (formats,
``--figure-format``, titles) is in ``figure_options``, free of matplotlib: importing this
package loads nothing, so that the CLI starts without matplotlib."""

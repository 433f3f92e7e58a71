"""Named starting settings for ``nassd train --preset NAME``, applied before ``--config``,
``--set`` and the flags.

``cpu``: the demo's narrow model (nassd.training.demo.DEMO_MODEL: the full architecture at
small widths, 32 planes from 0.5 m) with batches of 2. At 96x128 a step takes 0.65 s on a
quiet 2-core CPU (bench/results/cpu-train.json), where the default full-width model's first
step took 430 s: the preset of the README's command-line walk-through. Without a preset the model is the paper's
(for a GPU).
"""

from __future__ import annotations

from nassd.training.demo import DEMO_MODEL

PRESETS = {"cpu": {**DEMO_MODEL, "data.batch_size": 2}}

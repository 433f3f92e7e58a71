"""The training progress bar: against the time budget when there is one, else against steps.

A time-budgeted run usually stops long before its step limit, so a bar over steps would read
"12/100000" with an estimate of hours; its bar runs over the seconds instead and shows
``elapsed/budget s`` with the steps done and the steps per second measured so far.
"""

from __future__ import annotations

import time
from typing import Optional

from tqdm import tqdm


class TrainProgress:
    """``update(step, **postfix)`` after every step; ``close()`` at the end."""

    def __init__(self, steps: int, start_step: int, time_budget: Optional[float],
                 enabled: bool, file=None):
        self.steps, self.start_step, self.budget = steps, start_step, time_budget
        self.started = time.perf_counter()
        if time_budget is None:
            self.bar = tqdm(total=steps, initial=start_step, unit="step", desc="train",
                            disable=not enabled, dynamic_ncols=True, file=file)
        else:
            self.bar = tqdm(total=round(time_budget), unit="s", desc="train",
                            disable=not enabled, dynamic_ncols=True, file=file,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| "
                                       "{n:.0f}/{total:.0f} s{postfix}")

    def update(self, step: int, **postfix: str) -> None:
        if self.budget is None:
            self.bar.update(step - self.bar.n)
            self.bar.set_postfix(postfix, refresh=False)
            return
        elapsed = time.perf_counter() - self.started
        rate = (step - self.start_step) / max(elapsed, 1e-9)
        self.bar.update(min(elapsed, self.bar.total) - self.bar.n)
        self.bar.set_postfix({"step": f"{step} (max {self.steps})",
                              "steps/s": f"{rate:.2f}", **postfix}, refresh=False)

    def close(self) -> None:
        self.bar.close()

"""The training progress bar: against the time budget when there is one, else against steps.

A time-budgeted run usually stops long before its step limit, so a bar over steps would read
"12/100000" with an estimate of hours; its bar runs over the seconds instead and shows
``elapsed/budget s`` with the steps done and the steps per second measured so far.

Until the first step ends the bar says so (``train (first step)``): on a CPU the first step of
a large model can take minutes (allocations, the kernels' choices). A bar over steps then
starts its clock again, so that its rate and time left count the steps after the first one
(whose seconds it keeps showing); with the first step in them an estimate read 238 h for a run
of hours.
"""

from __future__ import annotations

import time
from typing import Optional

from tqdm import tqdm


FIRST_STEP = "train (first step)"


class TrainProgress:
    """``update(step, **postfix)`` after every step; ``close()`` at the end."""

    def __init__(self, steps: int, start_step: int, time_budget: Optional[float],
                 enabled: bool, file=None):
        self.steps, self.start_step, self.budget = steps, start_step, time_budget
        self.started = time.perf_counter()
        self.first_step: Optional[float] = None  # its seconds, once it ended
        if time_budget is None:
            self.bar = tqdm(total=steps, initial=start_step, unit="step", desc=FIRST_STEP,
                            disable=not enabled, dynamic_ncols=True, file=file)
        else:
            self.bar = tqdm(total=round(time_budget), unit="s", desc=FIRST_STEP,
                            disable=not enabled, dynamic_ncols=True, file=file,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| "
                                       "{n:.0f}/{total:.0f} s{postfix}")

    def update(self, step: int, **postfix: str) -> None:
        elapsed = time.perf_counter() - self.started
        if self.first_step is None:
            self.first_step = elapsed
            self.bar.set_description("train", refresh=False)
            if self.budget is None and not self.bar.disable:
                self.bar.unpause()  # the bar's clock leaves the first step out
                self.bar.update(step - self.bar.n)
                self.bar.last_print_n = self.bar.initial = step  # and so does its rate
        if self.budget is None:
            self.bar.update(step - self.bar.n)
            self.bar.set_postfix({**postfix, "first step": f"{self.first_step:.0f} s"},
                                 refresh=False)
            return
        rate = (step - self.start_step) / max(elapsed, 1e-9)
        self.bar.update(min(elapsed, self.bar.total) - self.bar.n)
        self.bar.set_postfix({"step": f"{step} (max {self.steps})",
                              "steps/s": f"{rate:.2f}", **postfix}, refresh=False)

    def close(self) -> None:
        self.bar.close()

"""CPU threads that survive a busy machine: OpenMP's waiting threads sleep instead of spinning.

torch's CPU kernels (and ours, through ``at::parallel_for``) run on libgomp's threads. At the
end of every parallel region a thread that is done waits for the others, and by libgomp's
default it spins for 300000 iterations first. On a machine whose cores are busy with other
processes the thread being waited for is descheduled, and the spinning ones burn the time
slices it needs: one training step of the demo's model took 24 s instead of 3.2 s with two
threads on two cores shared with other work, 84 s instead of 8.9 s with 4 more busy processes
(bench/RESULTS.md, "CPU threads").

``OMP_WAIT_POLICY=PASSIVE`` makes a waiting thread sleep at once. libgomp reads it once, when
it is loaded, so it must be in the environment before ``import torch``: the command line
(``nassd.cli``) and the test suite (``tests/conftest.py``) call :func:`configure_environment`
first thing. The thread count stays torch's (one per core this process may run on): fewer
threads were slower in the same measurements (11.4 s a step with one thread, 8.9 s with two
passive ones), since a process with more runnable threads gets more of a shared machine.

A user's own choice wins: ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT`` in the environment keeps
the wait policy as it is (``OMP_NUM_THREADS`` and ``torch.set_num_threads`` are never touched).

This module must not import torch: it runs before torch is loaded.
"""

from __future__ import annotations

import os
from typing import MutableMapping, Optional

# The environment variables by which a user chooses libgomp's wait policy.
WAIT_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")


def configure_environment(environ: Optional[MutableMapping[str, str]] = None) -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` unless the user chose a wait policy; call it before
    torch is imported. Returns whether it set it."""
    environ = os.environ if environ is None else environ
    if any(name in environ for name in WAIT_VARIABLES):
        return False
    environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return True

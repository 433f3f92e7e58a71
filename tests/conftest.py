"""Shared test settings: devices, dtypes and tolerances.

CPU tests always run; CUDA parameters are skipped without a GPU and run on one. A missing
extension is an error, not a skip: the tests exist to check the kernels.

The CPU threads follow the command line's policy (nassd.runtime.threads): OpenMP's waiting
threads sleep instead of spinning (set before torch is loaded), so that the suite does not
collapse on a busy machine; an OMP_WAIT_POLICY or GOMP_SPINCOUNT of the caller's is kept.
"""
import os

from nassd.runtime.threads import configure_environment

configure_environment()

import pytest  # noqa: E402
import torch  # noqa: E402

HAS_CUDA = torch.cuda.is_available()
cuda = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device")

DEVICES = ["cpu", pytest.param("cuda", marks=[cuda, pytest.mark.cuda])]

# Absolute/relative tolerances for kernel-vs-reference comparisons, per dtype. Half precision
# stores the output in 10 mantissa bits (bfloat16: 7), so its tolerance follows the output's
# resolution; the kernels accumulate in float32.
TOL = {
    torch.float64: dict(atol=1e-10, rtol=1e-9),
    torch.float32: dict(atol=1e-4, rtol=1e-4),
    torch.float16: dict(atol=2e-2, rtol=1e-2),
    torch.bfloat16: dict(atol=1e-1, rtol=5e-2),
}


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="also run the tests marked slow (the README's commands: minutes)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--slow"):
        return
    skip = pytest.mark.skip(reason="slow: run with pytest --slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


def noncontiguous(x: torch.Tensor) -> torch.Tensor:
    """The same values as x in a non-contiguous view (last dim doubled, then strided)."""
    y = torch.empty(*x.shape[:-1], 2 * x.shape[-1], dtype=x.dtype, device=x.device)
    y[..., ::2] = x
    return y[..., ::2]


@pytest.fixture
def fresh_seed():
    """A new seed on every run, printed so that a failure can be replayed with it
    (NASSD_SEED=<seed> pytest ... runs every test with that seed)."""
    replay = os.environ.get("NASSD_SEED")
    seed = int(replay) if replay else int.from_bytes(os.urandom(4), "little")
    print(f"fresh seed: {seed}")
    return seed

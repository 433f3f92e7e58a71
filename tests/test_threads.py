"""The CPU thread policy (nassd.runtime.threads): a passive OpenMP wait set before torch loads,
for the command line and the tests, and a user's own OMP_* choice kept."""
import os
import subprocess
import sys
from pathlib import Path

from nassd.runtime.threads import configure_environment

REPO = Path(__file__).resolve().parents[1]

# Records the wait policy in the environment at the moment torch is first imported.
_PROBE = """
import os, sys
seen = []
class Probe:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and not seen:
            seen.append(os.environ.get("OMP_WAIT_POLICY"))
        return None
sys.meta_path.insert(0, Probe())
import nassd.cli
print(seen[0] if seen else "torch not imported")
"""


def policy_when_torch_loads(**environ) -> str:
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS")}
    env.update(environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "python")]))
    done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                          text=True, check=True)
    return done.stdout.strip()


def test_the_command_line_sets_a_passive_wait_before_torch_is_loaded():
    assert policy_when_torch_loads() == "PASSIVE"


def test_a_users_wait_policy_or_spin_count_is_kept():
    assert policy_when_torch_loads(OMP_WAIT_POLICY="ACTIVE") == "ACTIVE"
    assert policy_when_torch_loads(GOMP_SPINCOUNT="300000") == "None"


def test_configure_environment_sets_passive_only_where_nothing_is_chosen():
    environ = {}
    assert configure_environment(environ) and environ == {"OMP_WAIT_POLICY": "PASSIVE"}
    for chosen in ({"OMP_WAIT_POLICY": "active"}, {"GOMP_SPINCOUNT": "0"}):
        environ = dict(chosen)
        assert not configure_environment(environ) and environ == chosen


def test_the_test_suite_runs_with_the_policy():
    # conftest.py applies it before importing torch; a run that set its own keeps its own.
    assert os.environ.get("OMP_WAIT_POLICY") or os.environ.get("GOMP_SPINCOUNT")

"""The README's commands, run in order at a small size, in a folder holding only the repository's
DeMoN samples (as a fresh clone's root does): each must succeed.

The commands are read from the README's ``bash`` blocks, so a command edited there is the
command tested. Only their sizes shrink (SMALL: scenes, steps, image sizes); lines that cannot
run here are left out for the reason SKIPPED gives.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sample_data import DEMON_SAMPLES

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

# Line start -> why it is not run here.
SKIPPED = {
    "pip ": "installs packages (the test runs the checkout)",
    "python -m venv": "makes an environment",
    "pytest": "the suite itself",
    "torchrun": "several processes, '...' stands for a command",
    "xdg-open": "opens a window",
    "nassd reconstruct photos/": "needs a folder of the user's photos (tests/test_reconstruct.py)",
    "nassd train --dataset": "the GPU's full-width model (minutes a step on a CPU)",
    "python -c": "prints the build information (tests/test_build.py)",
    "bash ": "a benchmark script",
    "PYTHONPATH=": "a development tool of the source tree (the mutation run takes 20 minutes: "
                   "tests/test_mutation_run.py)",
    "colmap ": "COLMAP's own program, not installed here (its fusion is run through pycolmap: "
               "tests/test_colmap_dense.py)",
}
# The small size: (pattern, replacement), applied in order to every command run.
SMALL = [
    (r"--scenes \d+", "--scenes 3"),
    (r"--steps \d+", "--steps 2"),
    (r"--height \d+ --width \d+", "--height 48 --width 64"),
    (r"--crop 96x128", "--crop 48x64"),
    (r"--size 96x128", "--size 48x64"),
    (r"--pixel 40,30", "--pixel 20,15"),
    (r"--workers \d+", "--workers 2"),
    (r"^nassd demo --pretrained", "nassd demo --pretrained --scenes 4 --size 48x64 --pictures 1"),
    (r"^nassd demo$", "nassd demo --steps 2 --scenes 4 --size 32x48 --pictures 1 "
                      "--budget-seconds 3600"),
    (r"^nassd infer --scene (\S+) --out-dir", r"nassd infer --scene \1 --size 48x64 --out-dir"),
    (r"^nassd viz --pixel \S+$", "nassd viz --size 48x64 --pixel 20,15"),
]


def readme_commands() -> list[str]:
    """Every command line of the README's ``bash`` blocks, continuations joined, comments cut."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            command = re.sub(r"\s+#.*$", "", line).strip()
            command = re.sub(r"\s+", " ", command)
            if command and not command.startswith("#"):
                commands.append(command)
    return commands


def skip_reason(command: str):
    return next((why for start, why in SKIPPED.items() if command.startswith(start)), None)


def small(command: str) -> str:
    for pattern, replacement in SMALL:
        command = re.sub(pattern, replacement, command)
    return command


def argv(command: str) -> list[str]:
    words = shlex.split(command)
    if words[0] == "nassd":
        return [sys.executable, "-m", "nassd.cli", *words[1:]]
    if words[0] == "python":
        return [sys.executable, str(REPO / words[1]), *words[2:]]
    raise AssertionError(f"README command of an unknown program: {command}")


def test_the_readme_has_the_walk_through_and_every_command_is_run_or_skipped_for_a_reason():
    commands = readme_commands()
    run = [c for c in commands if skip_reason(c) is None]
    assert any(c.startswith("nassd train --preset cpu --stage 2") for c in run), run
    assert any(c.startswith("nassd evaluate --checkpoint runs/s2/checkpoints/best.pt")
               for c in run), run
    for command in run:
        assert command.split()[0] in ("nassd", "python"), command
        # Paths inside the clone only: nothing absolute, nothing beside it.
        assert not re.search(r"(^|[\s=])(/|\.\./)", command), command


@pytest.mark.slow
def test_readme_commands_run_in_order(tmp_path):
    # The folder of a fresh clone, with only what the commands read from it.
    shutil.copytree(DEMON_SAMPLES, tmp_path / "data" / "demon_samples")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "python")]),
           "MPLBACKEND": "Agg"}
    ran = []
    for command in readme_commands():
        if skip_reason(command) is not None:
            continue
        command = small(command)
        done = subprocess.run(argv(command), cwd=tmp_path, env=env, capture_output=True,
                              text=True)
        assert done.returncode == 0, (f"README command failed ({done.returncode}): {command}\n"
                                      f"{done.stdout[-1500:]}\n{done.stderr[-3000:]}")
        ran.append(command)
    assert len(ran) >= 8, ran
    assert (tmp_path / "runs" / "s2" / "checkpoints" / "best.pt").is_file()
    assert (tmp_path / "runs" / "s1" / "loss.png").stat().st_size > 0

"""CPU thread policies on a busy machine: `nassd demo`'s training steps and a test subset's time.

For each thread policy, on the machine as it is ("quiet": without added load; the background
load of other work is recorded in every row) and with ``--load`` added busy processes
(``python -c "while True: pass"``) on its cores, it runs in one go:

- ``nassd demo --budget-seconds B`` in a fresh process: the training steps it made, the seconds
  it took (against its budget) and the threads it ran with (metrics.json);
- ``pytest -q`` on a fixed subset of the tests (``--tests``): wall seconds.

Policies (each sets or removes environment variables before the process starts; the command
line and the tests keep a user's OMP_* choice, so the old behaviour is reproducible):

- ``old``: libgomp's defaults as they were before nassd.runtime.threads: all cores, spin 300000
  iterations before sleeping (``GOMP_SPINCOUNT=300000``, what an unset GOMP_SPINCOUNT means;
  a spin count of the user's is kept, so this is the old behaviour exactly);
- ``new``: nothing set: nassd.runtime.threads decides (a passive wait, all cores);
- ``one``: one thread (``OMP_NUM_THREADS=1``, with the new passive wait), the workaround the
  collapse was first met with.

``--step-threads N ...`` adds, in each condition, one training step of the demo's model
(bench/bench_cpu_train.py at 96x64, batch 2) timed with ``OMP_NUM_THREADS=N`` for each N: whether
more threads than cores win a larger share of a loaded machine.

    PYTHONPATH=.:python python bench/bench_cpu_threads.py --json bench/results/cpu-threads.json
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORES = len(os.sched_getaffinity(0))
OMP_VARIABLES = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "MKL_NUM_THREADS")
POLICIES = {
    "old": {"GOMP_SPINCOUNT": "300000"},
    "new": {},
    "one": {"OMP_NUM_THREADS": "1"},
}
TESTS = ("tests/test_losses.py", "tests/test_models.py")


def environment(policy: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in OMP_VARIABLES}
    env.update(POLICIES[policy])
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "python")])
    return env


def run_demo(policy: str, budget: float, data: Path, work: Path) -> dict:
    out = work / f"demo-{policy}"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(data, out / "data")  # the same scenes, already written: not timed
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "nassd.cli", "demo", "--budget-seconds",
                           str(budget), "--out-dir", str(out), "--no-progress"],
                          env=environment(policy), cwd=work, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - started
    if done.returncode != 0:  # e.g. the budget leaves no time to train: a result, recorded
        return {"demo_steps": 0, "demo_seconds": None, "demo_wall_s": round(wall, 1),
                "threads": None, "demo_error": done.stdout.strip().splitlines()[-1]}
    facts = json.loads((out / "metrics.json").read_text())
    return {"demo_steps": facts["steps"], "demo_seconds": round(facts["seconds"], 1),
            "demo_train_s": round(facts["train_seconds"], 1), "demo_wall_s": round(wall, 1),
            "threads": facts.get("threads")}


def run_tests(policy: str, tests) -> dict:
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           *tests], env=environment(policy), cwd=ROOT,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"the test subset failed under policy {policy}:\n{done.stdout[-2000:]}")
    return {"tests_wall_s": round(wall, 1), "tests_summary": done.stdout.strip().splitlines()[-1]}


def time_step(threads: int, work: Path) -> dict:
    """One demo-model training step's median (bench_cpu_train.py) with ``threads`` threads."""
    out = work / f"step-{threads}.json"
    from nassd.runtime.threads import configure_environment

    env = dict(environment("new"), OMP_NUM_THREADS=str(threads))
    configure_environment(env)  # the wait policy the command line sets (bench_cpu_train.py's
    # own import of torch would otherwise run libgomp's spinning default)
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_cpu_train.py"), "--sizes",
                           "96x64:2", "--layouts", "channels_last_3d", "--warmup", "2", "--iters",
                           "6", "--json", str(out)], env=env, cwd=ROOT, capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise RuntimeError(f"bench_cpu_train.py failed with {threads} threads:\n"
                           f"{done.stderr[-2000:]}")
    (row,) = json.loads(out.read_text())["rows"]
    return {"threads": threads, "step_ms": round(row["channels_last_3d_ms"], 1)}


def start_load(count: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]


def stop_load(processes: list) -> None:
    for process in processes:
        process.kill()
    for process in processes:
        process.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--budget", type=float, default=120.0, help="demo --budget-seconds")
    parser.add_argument("--load", type=int, default=4, help="busy processes added")
    parser.add_argument("--policies", nargs="*", choices=POLICIES, default=list(POLICIES))
    parser.add_argument("--tests", nargs="+", default=list(TESTS), help="the test subset")
    parser.add_argument("--settle", type=float, default=30.0,
                        help="seconds between starting the load and the first loaded run "
                             "(the load average follows with a 1-minute time constant)")
    parser.add_argument("--no-demo", action="store_true",
                        help="time the tests only (e.g. --tests tests: the whole suite)")
    parser.add_argument("--step-threads", type=int, nargs="*", default=[],
                        help="also time one training step with each of these thread counts")
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args()

    import torch

    rows, steps = [], []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        data = work / "data"
        # The demo's default scenes, written once (the demo reuses a folder holding them).
        sys.path[:0] = [str(ROOT), str(ROOT / "python")]
        from nassd.training.demo import make_data
        make_data(data, 24, (64, 96), 0, "solid")
        for condition in ("quiet", "loaded"):
            load = []
            if condition == "loaded":
                load = start_load(args.load)
                time.sleep(args.settle)
            try:
                for policy in args.policies:
                    row = {"condition": condition, "policy": policy,
                           "environment": POLICIES[policy] or "(none: nassd decides)",
                           "loadavg_1min_before": round(os.getloadavg()[0], 2)}
                    if not args.no_demo:
                        row.update(run_demo(policy, args.budget, data, work))
                    row.update(run_tests(policy, args.tests))
                    row["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                for threads in args.step_threads:
                    steps.append({"condition": condition, **time_step(threads, work),
                                  "loadavg_1min": round(os.getloadavg()[0], 2)})
                    print(json.dumps(steps[-1]), flush=True)
            finally:
                stop_load(load)

    # A loaded row's training speed (steps per second of training) over the quiet row's: the
    # share of the quiet steps the demo could reach if nothing but training took its time.
    quiet = {r["policy"]: r for r in rows if r["condition"] == "quiet"}
    for r in rows:
        if "demo_steps" not in r:   # --no-demo
            continue
        base = quiet.get(r["policy"], {})
        r["steps_of_quiet"] = round(r["demo_steps"] / max(base.get("demo_steps", 0), 1), 3)
        if r.get("demo_train_s") and base.get("demo_train_s") and base["demo_steps"]:
            r["speed_of_quiet"] = round((r["demo_steps"] / r["demo_train_s"])
                                        / (base["demo_steps"] / base["demo_train_s"]), 3)
    print(f"\n{'policy':8} {'condition':8} {'load':>5} {'threads':>7} {'steps':>6} "
          f"{'of quiet':>8} {'speed':>6} {'demo s':>7} {'tests s':>8}")
    for r in rows:
        print(f"{r['policy']:8} {r['condition']:8} {r['loadavg_1min_before']:5.1f} "
              f"{str(r.get('threads')):>7} {r.get('demo_steps', 0):6d} "
              f"{r.get('steps_of_quiet', float('nan')):8.0%} "
              f"{r.get('speed_of_quiet', float('nan')):6.0%} {r.get('demo_seconds') or 0:7.1f} "
              f"{r['tests_wall_s']:8.1f}")
    if args.json:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                                capture_output=True, text=True).stdout.strip()
        result = {"card": f"{CORES}-core CPU VM", "torch": torch.__version__, "commit": commit,
                  "command": "PYTHONPATH=.:python python bench/bench_cpu_threads.py "
                             + shlex.join(sys.argv[1:]),
                  "quiet": "without the added busy processes; the machine's own background "
                           "load (other work) is in loadavg_1min_before/after",
                  "added_load": f"{args.load} x python -c 'while True: pass'",
                  "tests": list(args.tests), "demo_budget_s": args.budget, "rows": rows,
                  "steps": steps}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()

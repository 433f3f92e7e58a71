"""Mutation run: plant the committed mutants of tools/mutants.toml one at a time, run the tests
named for each, revert, and write the kill rate and the survivors to a results file.

A mutant is killed when its tests fail (or time out, or no longer import); it survives when
they pass. Before planting anything the unmutated tests of the selection are run once and must
pass, so a kill always comes from the mutant. Every snippet must occur exactly once in its
file: the run stops before changing anything if one does not (after a file moves, re-point its
``file``; ``--check`` validates the list alone). C++ mutants rebuild the extension
(tools/dev_build.sh into build/mutation) for each mutant; the extension in nassd_ext/ is
restored afterwards. Not part of the regular test suite: run it before a release and after
large changes.

    PYTHONPATH=.:python OMP_NUM_THREADS=1 python tools/mutation_run.py            # Python list
    PYTHONPATH=.:python OMP_NUM_THREADS=1 python tools/mutation_run.py --kind cpp # rebuilds
    python tools/mutation_run.py --check                                          # list only

Results (``--out``, default bench/results/mutation.json) are merged by mutant id with the
rows already there, so a Python run and a C++ run add up; the summary is recomputed.
"""
from __future__ import annotations

import argparse
import datetime
import glob
import json
import os
import platform
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_LIST = "tools/mutants.toml"
DEFAULT_OUT = "bench/results/mutation.json"
KINDS = ("python", "cpp")
FIELDS = {"id", "kind", "file", "find", "replace", "tests", "bug", "equivalent", "timeout"}
REQUIRED = ("id", "kind", "file", "find", "replace", "tests", "bug")
BUILD_DIR = "build/mutation"


class ListError(ValueError):
    """The mutant list is malformed or does not match the sources."""


def load_mutants(path: Path) -> list[dict]:
    """The [[mutant]] entries of a TOML list, with every field checked."""
    try:
        entries = tomllib.loads(path.read_text()).get("mutant", [])
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ListError(f"--list {path}: cannot read the mutant list ({error})") from error
    problems, seen = [], set()
    for i, m in enumerate(entries):
        name = m.get("id", f"entry {i}")
        missing = [f for f in REQUIRED if f not in m]
        unknown = sorted(set(m) - FIELDS)
        if missing or unknown:
            problems.append(f"{name}: missing {missing}, unknown {unknown}")
            continue
        if m["id"] in seen:
            problems.append(f"{name}: duplicate id")
        seen.add(m["id"])
        if m["kind"] not in KINDS:
            problems.append(f"{name}: kind must be one of {KINDS}, got {m['kind']!r}")
        if not m["tests"] or not all(isinstance(t, str) for t in m["tests"]):
            problems.append(f"{name}: tests must be a non-empty list of pytest node ids")
        if m["find"] == m["replace"]:
            problems.append(f"{name}: replace is the same as find")
    if problems:
        raise ListError(f"{path}: " + "; ".join(problems))
    return entries


def check_snippets(mutants: list[dict]) -> None:
    """Every snippet occurs exactly once in its file, and every test file exists."""
    problems = []
    for m in mutants:
        path = REPO / m["file"]
        if not path.is_file():
            problems.append(f"{m['id']}: no such file {m['file']}")
            continue
        count = path.read_text().count(m["find"])
        if count != 1:
            problems.append(f"{m['id']}: snippet found {count} times in {m['file']} "
                            f"(expected once): {m['find']!r}")
        for test in m["tests"]:
            if not (REPO / test.split("::")[0]).is_file():
                problems.append(f"{m['id']}: no such test file {test.split('::')[0]}")
    if problems:
        raise ListError("the mutant list does not match the sources:\n  " + "\n  ".join(problems))


def _drop_bytecode(path: Path) -> None:
    # A same-size edit within the second of the last compile could reuse a stale .pyc.
    for pyc in glob.glob(str(path.parent / "__pycache__" / f"{path.stem}.*.pyc")):
        os.remove(pyc)


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "python")]
                                        + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_tests(tests: list[str], timeout: float) -> tuple[str, int | None, str, float]:
    """(outcome, return code, first failing test or last output line, seconds) of one pytest
    run; outcome "passed", "failed", "error" (collection/import) or "timeout"."""
    cmd = [sys.executable, "-m", "pytest", "-o", "addopts=", "-x", "-q", "-p", "no:cacheprovider",
           *tests]  # in order, in one process (no workers): -x stops at the first kill
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", None, f"over {timeout:.0f} s", time.perf_counter() - start
    seconds = time.perf_counter() - start
    out = proc.stdout + proc.stderr
    failed = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", out, re.M)
    lines = [line for line in out.strip().splitlines() if line.strip()]
    detail = failed[0] if failed else (lines[-1] if lines else "")
    outcome = {0: "passed", 1: "failed"}.get(proc.returncode, "error")
    if proc.returncode in (4, 5):  # usage error / no tests collected: the list is wrong
        raise ListError(f"pytest {' '.join(tests)}: exit {proc.returncode}: {detail}")
    return outcome, proc.returncode, detail, seconds


def rebuild(timeout: float) -> tuple[bool, str]:
    """Build the extension into BUILD_DIR and copy it into nassd_ext/ (tools/dev_build.sh)."""
    env = dict(os.environ, PYTHON=sys.executable, BUILD_DIR=BUILD_DIR)
    try:
        proc = subprocess.run(["bash", "tools/dev_build.sh"], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"build over {timeout:.0f} s"
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    return proc.returncode == 0, lines[-1] if lines else ""


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=REPO,
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=REPO, capture_output=True, text=True).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


class _Terminated(Exception):
    pass


def _on_sigterm(signum, frame):
    raise _Terminated(f"signal {signum}")


def run_mutant(m: dict, timeout: float, build_timeout: float) -> dict:
    """Plant one mutant, run its tests, revert (always). Returns its result row."""
    path = REPO / m["file"]
    original = path.read_bytes()
    text = original.decode()
    row = {"id": m["id"], "kind": m["kind"], "file": m["file"], "bug": m["bug"],
           "tests": m["tests"]}
    try:
        path.write_text(text.replace(m["find"], m["replace"], 1))
        if m["kind"] == "python":
            _drop_bytecode(path)
        else:
            built, detail = rebuild(build_timeout)
            if not built:
                row.update(status="killed", outcome="build failed", detail=detail, seconds=0.0)
                return row
        outcome, rc, detail, seconds = run_tests(m["tests"], m.get("timeout", timeout))
    finally:
        path.write_bytes(original)
        if m["kind"] == "python":
            _drop_bytecode(path)
    row.update(status="survived" if outcome == "passed" else "killed", outcome=outcome,
               returncode=rc, detail=detail, seconds=round(seconds, 1))
    return row


def summarise(rows: list[dict], mutants: list[dict]) -> dict:
    """Kill rates per kind and over all: killed / all, and killed / (all - argued equivalent)."""
    equivalent = {m["id"] for m in mutants if m.get("equivalent")}
    out = {}
    for kind in (*KINDS, "all"):
        sel = [r for r in rows if kind in ("all", r["kind"])]
        if not sel:
            continue
        killed = sum(r["status"] == "killed" for r in sel)
        survived = [r["id"] for r in sel if r["status"] == "survived"]
        eq = [i for i in survived if i in equivalent]
        scored = len(sel) - len(eq)
        out[kind] = {"mutants": len(sel), "killed": killed, "survived": len(survived),
                     "survived_equivalent": len(eq),
                     "kill_rate": round(killed / len(sel), 4),
                     "kill_rate_without_equivalent": round(killed / scored, 4) if scored else None}
    return out


def write_results(out_path: Path, new_rows: list[dict], mutants: list[dict], facts: dict) -> dict:
    """Merge new_rows into the results file by id (rows of mutants no longer listed dropped)."""
    listed = {m["id"]: m for m in mutants}
    old = []
    if out_path.is_file():
        try:
            old = json.loads(out_path.read_text()).get("rows", [])
        except (OSError, json.JSONDecodeError):
            old = []
    by_id = {r["id"]: r for r in old if r.get("id") in listed}
    by_id.update({r["id"]: r for r in new_rows})
    rows = [by_id[i] for i in listed if i in by_id]
    for r in rows:
        eq = listed[r["id"]].get("equivalent")
        if r["status"] == "survived" and eq:
            r["equivalent"] = eq
        else:
            r.pop("equivalent", None)
    survivors = [{"id": r["id"], "file": r["file"], "bug": r["bug"],
                  "equivalent": r.get("equivalent")} for r in rows if r["status"] == "survived"]
    not_run = [i for i in listed if i not in by_id]
    result = {"facts": facts, "summary": summarise(rows, mutants), "survivors": survivors,
              "not_run": not_run, "rows": rows}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_suffix(out_path.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, out_path)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--list", default=DEFAULT_LIST, help="the mutant list (TOML)")
    p.add_argument("--kind", choices=(*KINDS, "all"), default="python",
                   help="which mutants (cpp rebuilds the extension for each)")
    p.add_argument("--only", nargs="+", metavar="ID", help="only these mutant ids")
    p.add_argument("--out", default=DEFAULT_OUT, help="results file (merged by mutant id)")
    p.add_argument("--no-write", action="store_true", help="print only, write no results file")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per mutant's tests")
    p.add_argument("--build-timeout", type=float, default=1800.0, help="seconds per rebuild")
    p.add_argument("--skip-baseline", action="store_true",
                   help="do not run the unmutated tests first")
    p.add_argument("--check", action="store_true",
                   help="check the list against the sources and exit")
    p.add_argument("--machine", default=f"{os.cpu_count()}-core CPU",
                   help="the machine, in words, for the results file")
    args = p.parse_args(argv)
    if args.timeout <= 0 or args.build_timeout <= 0:
        p.error("--timeout and --build-timeout must be positive")

    try:
        mutants = load_mutants(REPO / args.list)
        selected = [m for m in mutants if args.kind in ("all", m["kind"])]
        if args.only:
            unknown = sorted(set(args.only) - {m["id"] for m in mutants})
            if unknown:
                raise ListError(f"--only: no mutant named {', '.join(unknown)}")
            selected = [m for m in mutants if m["id"] in args.only]
        check_snippets(mutants if args.check else selected)
    except ListError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.check:
        counts = {k: sum(m["kind"] == k for m in mutants) for k in KINDS}
        print(f"{args.list}: {len(mutants)} mutants ({counts}), every snippet found once")
        return 0

    commit = git_commit()  # before anything is planted
    previous_handler = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        if not args.skip_baseline:
            tests = sorted({t for m in selected for t in m["tests"]})
            print(f"baseline: {len(tests)} test ids unmutated ...", flush=True)
            outcome, _, detail, seconds = run_tests(tests, args.timeout * 4)
            if outcome != "passed":
                print(f"error: the unmutated tests do not pass ({outcome}: {detail}); "
                      "fix them before measuring", file=sys.stderr)
                return 1
            print(f"baseline: passed in {seconds:.0f} s", flush=True)
        extension = sorted(glob.glob(str(REPO / "nassd_ext" / "_C*.so")))
        saved = {so: Path(so).read_bytes() for so in extension} if any(
            m["kind"] == "cpp" for m in selected) else {}
        rows = []
        try:
            for i, m in enumerate(selected, 1):
                row = run_mutant(m, args.timeout, args.build_timeout)
                rows.append(row)
                print(f"[{i}/{len(selected)}] {row['status']:8s} {m['id']} "
                      f"({row['outcome']}, {row.get('seconds', 0):.0f} s: {row['detail']})",
                      flush=True)
        finally:
            for so, data in saved.items():  # the extension built from the unmutated sources
                Path(so).write_bytes(data)
    except (ListError, _Terminated, KeyboardInterrupt) as error:
        print(f"error: stopped ({error}); every planted file was reverted", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous_handler)

    facts = {"commit": commit,
             "command": "python tools/mutation_run.py " + " ".join(argv if argv is not None
                                                                   else sys.argv[1:]),
             "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%MZ"),
             "machine": args.machine, "python": platform.python_version(),
             "torch": _torch_version(), "list": args.list,
             "tool": "tools/mutation_run.py: the committed list, applied and reverted one at a time"}
    for r in rows:
        r["commit"], r["date"] = facts["commit"], facts["date"]
    if args.no_write:
        summary = summarise(rows, mutants)
    else:
        summary = write_results(REPO / args.out, rows, mutants, facts)["summary"]
        print(f"wrote {args.out}")
    print(json.dumps(summary, indent=1))
    return 0


def _torch_version() -> str:
    try:
        import torch
        return torch.__version__
    except ImportError:
        return "not installed"


if __name__ == "__main__":
    sys.exit(main())

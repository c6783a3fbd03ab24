"""Mutation score of the core modules, per module (issue 19), with cosmic-ray.

    python benchmarks/mutation.py [MODULE ...] [--config benchmarks/mutation.toml] [--json OUT] [--keep DIR]

For each module of the config: copy the project (its files, not .git or .venv) to a scratch
directory, make a cosmic-ray session of that module's mutants, drop the ones out of scope (other
functions, other operators; see the config), run the module's fast tests (those of its test files
not marked `slow`) on each remaining mutant
with NUMBA_DISABLE_JIT=1 (cosmic-ray mutates the copy in place, one mutant at a time, and restores
it), and report killed / non-equivalent mutants. The surviving mutants' diffs go to --json (and are
printed), the listed equivalent ones are counted apart. Runs at low priority (nice 10), one mutant
at a time: the machine is shared.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CR = [sys.executable, "-m", "cosmic_ray.cli"]
COPY_IGNORE = shutil.ignore_patterns(".git", ".venv", "__pycache__", "*.sqlite", ".pytest_cache", "*.mcap", "out")


def _scope_lines(source: str, definitions: list[str] | None, ranges: list[list[int]] | None) -> set[int] | None:
    """Lines in scope: those of the named definitions (`f` or `Class.method`) and explicit ranges;
    None (all lines) when neither is given."""
    if not definitions and not ranges:
        return None
    lines: set[int] = set()
    tree = ast.parse(source)
    found: set[str] = set()

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if definitions and name in definitions:
                    found.add(name)
                    lines.update(range(child.lineno, child.end_lineno + 1))
                visit(child, f"{name}.")

    visit(tree, "")
    missing = set(definitions or ()) - found
    if missing:
        raise SystemExit(f"mutation config: no definition {sorted(missing)}")
    for lo, hi in ranges or ():
        lines.update(range(lo, hi + 1))
    return lines


def _cr(*args: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([*CR, *args], cwd=cwd, env=env, capture_output=True, text=True)


def run_module(name: str, spec: dict, run_cfg: dict, equivalents: list[dict], work: Path, env: dict) -> dict:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    path = spec["path"]
    source = (work / path).read_text()
    src_lines = source.splitlines()
    scope = _scope_lines(source, spec.get("definitions"), spec.get("lines"))
    tests = " ".join(spec["tests"])
    test_command = f"{sys.executable} -m pytest -x -q -p no:cacheprovider -m 'not slow' {tests}"
    cfg = work / f"mutation-{name}.toml"
    cfg.write_text(
        "[cosmic-ray]\n"
        f"module-path = {json.dumps(path)}\n"
        f"timeout = {float(run_cfg.get('timeout_s', 60.0))}\n"
        "excluded-modules = []\n"
        f"test-command = {json.dumps(test_command)}\n"
        "[cosmic-ray.distributor]\nname = \"local\"\n")
    session = work / f"mutation-{name}.sqlite"
    r = _cr("init", str(cfg), str(session), cwd=work, env=env)
    if r.returncode:
        raise SystemExit(f"{name}: cosmic-ray init failed:\n{r.stdout}{r.stderr}")
    ops = [re.compile(p) for p in run_cfg["operators"]]
    eq = [e for e in equivalents if e["module"] == name]
    in_scope: list[tuple[str, int, str]] = []
    with use_db(str(session), WorkDB.Mode.open) as db:
        skip = []
        for item in db.pending_work_items:
            m = item.mutations[0]
            op = m.operator_name.removeprefix("core/")
            line = m.start_pos[0]
            if (scope is not None and line not in scope) or not any(p.search(op) for p in ops):
                skip.append(item.job_id)
                continue
            in_scope.append((item.job_id, line, op))
        db.set_multiple_results(skip, WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
    r = _cr("baseline", str(cfg), cwd=work, env=env)
    if r.returncode:
        raise SystemExit(f"{name}: the tests fail on the unmutated code:\n{r.stdout[-3000:]}{r.stderr[-3000:]}")
    t0 = time.monotonic()
    r = _cr("exec", str(cfg), str(session), cwd=work, env=env)
    if r.returncode:
        raise SystemExit(f"{name}: cosmic-ray exec failed:\n{r.stdout[-3000:]}{r.stderr[-3000:]}")
    killed, survived, incompetent = 0, [], 0
    equivalent: list[dict] = []
    with use_db(str(session), WorkDB.Mode.open) as db:
        results = dict(db.results)
        for job_id, line, op in in_scope:
            res = results.get(job_id)
            if res is None:
                raise SystemExit(f"{name}: mutant {job_id} has no result")
            if res.test_outcome is None:
                incompetent += 1  # the worker could not even run (e.g. the mutant does not parse)
            elif res.is_killed:
                killed += 1
            else:
                text = src_lines[line - 1]
                added = [d[1:] for d in (res.diff or "").splitlines() if d.startswith("+") and not d.startswith("+++")]
                reason = next((e["reason"] for e in eq if e["contains"] in text and re.search(e["operator"], op)
                               and all(e.get("mutated", "") in a for a in added[:1])), None)
                entry = {"line": line, "operator": op, "source": text.strip(), "diff": res.diff}
                if reason is None:
                    survived.append(entry)
                else:
                    equivalent.append({**entry, "reason": reason})
    n = killed + len(survived)
    return {"module": name, "path": path, "mutants": n, "killed": killed, "survived": len(survived),
            "equivalent": len(equivalent), "equivalents": equivalent, "not_run": incompetent,
            "score": killed / n if n else 1.0, "seconds": round(time.monotonic() - t0, 1),
            "survivors": survived, "command": f"python benchmarks/mutation.py {name}"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", help="module names of the config (default: all)")
    ap.add_argument("--config", default=str(ROOT / "benchmarks" / "mutation.toml"))
    ap.add_argument("--json", help="write the per-module results (survivors' diffs included) here")
    ap.add_argument("--keep", help="scratch directory to use and keep (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    cfg = tomllib.loads(Path(args.config).read_text())
    names = args.modules or list(cfg["modules"])
    unknown = set(names) - set(cfg["modules"])
    if unknown:
        ap.error(f"unknown module(s) {sorted(unknown)}; the config has {sorted(cfg['modules'])}")
    with contextlib.suppress(OSError):
        os.nice(10)
    scratch = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="skein-mutation-"))
    work = scratch / "tree"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(ROOT, work, ignore=COPY_IGNORE)
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    env["PYTHONPATH"] = str(work)  # the copy's packages, not the editable install's
    out = []
    try:
        for name in names:
            res = run_module(name, cfg["modules"][name], cfg["run"], cfg.get("equivalent", []), work, env)
            out.append(res)
            print(f"{name:<13} {res['killed']:>4} / {res['mutants']:<4} killed  {100 * res['score']:6.1f} %  "
                  f"({res['equivalent']} equivalent, {res['not_run']} not run, {res['seconds']:.0f} s)", flush=True)
            for s in res["survivors"]:
                print(f"    survived: line {s['line']} {s['operator']}: {s['source']}", flush=True)
    finally:
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)
    return 0 if all(r["score"] >= 0.9 for r in out) else 1


if __name__ == "__main__":
    sys.exit(main())

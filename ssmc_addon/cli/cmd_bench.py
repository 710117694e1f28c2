"""`bench [NAME ...] [--list] [--quick] [--args "ARGS"]`: run benchmarks/bench_<NAME>.py (all when no NAME).

Each benchmark is a standalone script that prints its numbers and writes JSON + a PNG chart + the
command that made them into benchmarks/results/ (docs/developer.md, "Benchmarks"). This command
only finds and runs them, one after another, in this interpreter, streaming their output; ARGS
after `--` are passed to every script. Exit 0 when all succeed, 2 for an unknown name, 1 when a
benchmark fails.
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from ..errors import SSMCInputError

BENCH_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


def available() -> dict[str, Path]:
    """name -> script path, for every benchmarks/bench_<name>.py."""
    if not BENCH_DIR.is_dir():
        return {}
    return {p.stem[len("bench_"):]: p for p in sorted(BENCH_DIR.glob("bench_*.py"))}


def _first_doc_line(path: Path) -> str:
    import ast
    try:
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    except (SyntaxError, UnicodeDecodeError) as exc:
        return f"(unreadable: {exc.__class__.__name__})"
    return doc.strip().splitlines()[0] if doc.strip() else ""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("names", nargs="*", metavar="NAME",
                   help="benchmark(s) to run: benchmarks/bench_NAME.py (default: all)")
    p.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    p.add_argument("--args", dest="script_args", default="", metavar='"ARGS"',
                   help='arguments passed to every benchmark script, as one string (e.g. --args "--quick")')
    p.add_argument("--quick", action="store_true",
                   help="pass --quick to every benchmark script (small sizes; `bench pareto --quick` < 5 min)")


def run(args) -> int:
    benches = available()
    if args.list:
        if not benches:
            print(f"no benchmarks in {BENCH_DIR}")
        for name, path in benches.items():
            print(f"{name:20s} {_first_doc_line(path)}")
        return 0
    names = list(args.names)
    try:
        extra = shlex.split(args.script_args or "")
    except ValueError as exc:
        raise SSMCInputError(f"cannot split {args.script_args!r}: {exc}", field="--args") from None
    if getattr(args, "quick", False) and "--quick" not in extra:
        extra.append("--quick")
    unknown = [n for n in names if n not in benches]
    if unknown:
        raise SSMCInputError(f"unknown benchmark {', '.join(repr(n) for n in unknown)}; available: "
                             f"{', '.join(benches) or 'none'}", file=BENCH_DIR, field="NAME")
    if not names:
        if not benches:
            raise SSMCInputError("no benchmarks found (expected bench_<name>.py)", file=BENCH_DIR)
        names = list(benches)
    failed = []
    env = dict(os.environ, PYTHONNOUSERSITE="1")
    for k, name in enumerate(names, 1):
        print(f"==== bench {k}/{len(names)}: {name} ({benches[name].relative_to(BENCH_DIR.parent)}) ====",
              flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(benches[name]), *extra], cwd=BENCH_DIR.parent, env=env)
        print(f"==== bench {name}: exit {rc} after {time.perf_counter() - t0:.1f} s ====", flush=True)
        if rc != 0:
            failed.append(name)
    if failed:
        print(f"bench: FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0

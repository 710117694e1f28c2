"""Mutation check (issue #26, "What must be shown"): each test that was made able to fail is run
against a deliberately broken implementation, and must fail.

    python tools/mutation_check.py [--list] [--only ID ...] [--series current|lts] [--skip-slow]
                                   [--no-baseline] [--timeout 900] [--json PATH]

Each entry of MUTATIONS names a file of the checkout, a regular expression that must match there
exactly once (so a renamed or moved line makes the check say so instead of mutating nothing), its
replacement, and the pytest node id(s) that must catch it. For every run this script makes a scratch
copy of the committed tree (`git worktree add --detach` of HEAD in a temporary folder, with the
checkout's `.venv` / `.venv-lts` and `../shared` linked beside it; uncommitted changes are not in
it: commit first), runs each node once unmutated (the baseline: it must pass, or the mutation
result would mean nothing), then per mutation: apply it, run the node(s) with `./ssmc test`,
record FAILED as expected / SURVIVED, `git checkout HEAD -- .` and `git clean -fdq`. With
`--old REF` each mutation is also run against the test files as they are at REF (the tests before
they were made able to fail): "pass (let it through)" there is what this work fixed. The worktree is
removed afterwards (also on Ctrl-C). Exit status 0 when every mutation applied was caught and
every baseline passed, 1 otherwise, 2 for a bad argument.

When a file is renamed or split (e.g. core/shading/rtrung.py, fitting.py), update `file` (and, if the line
moved into another file, the regex) of its entries here; `--list` prints them.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (id, file, regex matching exactly once, replacement, test node ids, why the test must catch it)
MUTATIONS = [
    dict(id="phong-lobe-exponent", file="ssmc_addon/core/shading/realtime.py",
         find=r"return hapke\.facet_tilt_cos\(geom\) \*\* float\(zeta\)",
         repl="return hapke.facet_tilt_cos(geom) ** (0.5 * float(zeta))",
         tests=["tests/core/test_rtrung.py::test_phong_rung_flat_plane_known_answer"],
         why="the rung's Phong lobe is (h.n)^(zeta/2): the textbook formula in the test disagrees "
             "(the old known answer used this same phong_r and passed)"),
    dict(id="starting-guess-admits-phong", file="ssmc_addon/core/render/methodchoice.py",
         find=r'if r\["settings"\]\["method"\] != "deferred":',
         repl='if r["settings"]["method"] not in ("deferred", "phong"):',
         tests=["tests/core/test_rtrung.py::test_methodchoice_on_the_committed_table_starts_from_the_cheapest_deferred_rung"],
         why="the committed table's cheaper Phong rung becomes the starting guess"),
    dict(id="starting-guess-dearest", file="ssmc_addon/core/render/methodchoice.py",
         find=r'r = min\(ok, key=lambda r: \(r\["time_ratio"\], r\["p99"\]\)\)',
         repl='r = max(ok, key=lambda r: (r["time_ratio"], r["p99"]))',
         tests=["tests/core/test_rtrung.py::test_methodchoice_on_the_committed_table_starts_from_the_cheapest_deferred_rung"],
         why="the dearest rung within the budget instead of the cheapest"),
    dict(id="phong-rung-direct-x1.6", file="ssmc_addon/core/shading/rtrung.py",
         find=r"out\[m\] = direct \* r \* vis\[m\]\[:, None\]",
         repl="out[m] = 1.6 * direct * r * vis[m][:, None]",
         tests=["tests/render/test_realtime_rung.py::test_realtime_rungs_render_with_a_finite_error"],
         why="the Phong rung's sunlit term 60 % too bright: the median error passes the old "
             "'below 100 %' but not sqrt(2) x the documented fit RMS"),
    dict(id="realtime-rung-base-x0.4", file="ssmc_addon/core/shading/rtrung.py",
         find=r'return \{"base_color": \[float\(v\) for v in pr\["base_color"\]\],',
         repl='return {"base_color": [0.4 * float(v) for v in pr["base_color"]],',
         tests=["tests/render/test_realtime_rung.py::test_realtime_rungs_render_with_a_finite_error"],
         why="the Principled rung's base colour 60 % too dark"),
    dict(id="retrieve-w-sigma-small", file="ssmc_addon/core/classification/classify.py",
         find=r"s_out\[idx\] = np\.where\(ok, sig, np\.nan\)",
         repl="s_out[idx] = np.where(ok, sig / 1.5, np.nan)",
         tests=["tests/core/test_classify_core.py::test_classify_retrieve_w_recovers_the_library_w"],
         why="stated sigmas 1.5x too small (the old '99 % within 4 sigma' passed this)"),
    dict(id="retrieve-w-sigma-large", file="ssmc_addon/core/classification/classify.py",
         find=r"s_out\[idx\] = np\.where\(ok, sig, np\.nan\)",
         repl="s_out[idx] = np.where(ok, sig * 1.5, np.nan)",
         tests=["tests/core/test_classify_core.py::test_classify_retrieve_w_recovers_the_library_w"],
         why="stated sigmas 1.5x too large"),
    dict(id="retrieve-w-quality-cut", file="ssmc_addon/core/classification/classify.py",
         find=r"w_out\[idx\] = np\.where\(ok, w_hat, np\.nan\)",
         repl="w_out[idx] = np.where(ok & (sig <= 0.018), w_hat, np.nan)",
         tests=["tests/core/test_classify_core.py::test_classify_retrieve_w_recovers_the_library_w"],
         why="NaN where the stated sigma exceeds 0.018 (a quality cut: at SNR 100, 0.14 % of the "
             "pixel-bands of 12 / 901 / 902, 3.9 % of all but the black body's: the old 5 % allowance "
             "passed it; none without noise)"),
    dict(id="lut-bound-under-reported", file="ssmc_addon/core/shading/shaderlut.py",
         find=r"return float\(np\.max\(self\.error_rel\)\)",
         repl="return 0.9 * float(np.max(self.error_rel))",
         tests=["tests/core/test_failure_maps.py::test_failure_map_lut_grows_towards_the_horizon"],
         why="the bake reports 0.9 x its measured bound (the old 1.1x slack passed it)"),
    dict(id="eq431-grid-ends", file="ssmc_addon/core/shading/realtime.py",
         find=r"lo = brentq\(f, grid\[left\[-1\]\], z_best, xtol=xtol\) if left else float\(grid\[0\]\)",
         repl="lo = float(grid[left[-1] + 1]) if left else float(grid[0])",
         tests=["tests/core/test_realtime_core.py::test_eq_4_3_1_claim_and_its_range",
                "tests/core/test_realtime_core.py::test_eq_4_3_1_interval_ends_by_root_finding"],
         why="the 7 % interval's lower end from the zeta grid (the old artefact), not the root"),
    dict(id="fit-dof-without-p", file="ssmc_addon/core/fit/fitting.py",
         find=r"dof = max\(N - p, 1\)",
         repl="dof = max(N, 1)",
         tests=["tests/core/test_fit_unchanged.py::test_gonio_fit_unchanged[BC03-0-plain]"],
         why="the reduced chi-square's degrees of freedom forget the fitted parameters: sigmas shrink"),
    dict(id="import-cycle", file="ssmc_addon/core/physics/hfunc.py",
         find=r"^import numpy as np$",
         repl="import numpy as np\nfrom . import hapke  # noqa: F401  (mutation: hapke imports hfunc)",
         tests=["tests/core/test_structure_architecture.py::test_no_import_cycle"],
         why="a new import cycle core.physics.hfunc <-> core.physics.hapke"),
    dict(id="module-missing-from-doc", file="ssmc_addon/core/zz_mutation_undocumented.py", create=True,
         repl='"""A core module docs/architecture.md does not describe (mutation)."""\n',
         tests=["tests/core/test_structure_architecture.py::test_every_core_module_is_in_the_architecture_doc"],
         why="a core module missing from docs/architecture.md"),
    dict(id="tiles-failed-attempts-uncounted", file="ssmc_addon/core/scale/scaleout.py", slow=True,
         find=r'prog\["failed_attempts"\] \+= len\(ta\["failed"\]\)',
         repl='prog["failed_attempts"] += 0',
         tests=["tests/render/test_scaleout_tiles.py::test_killed_worker_every_tile_once_and_rerun_skips"],
         why="the killed worker's lost attempt not counted (issue #30 item 5)"),
]


def _run(cmd, cwd, timeout=None, check=True):
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return r


def apply(tree: Path, m: dict) -> str | None:
    """Apply mutation m in tree; None if applied, else why not."""
    path = tree / m["file"]
    if m.get("create"):
        if path.exists():
            return f"{m['file']} exists already"
        path.write_text(m["repl"])
        return None
    if not path.is_file():
        return f"{m['file']} not found (renamed? update MUTATIONS)"
    text = path.read_text()
    hits = list(re.finditer(m["find"], text, flags=re.M))
    if len(hits) != 1:
        return f"pattern matches {len(hits)} times in {m['file']} (expected 1: update MUTATIONS)"
    path.write_text(text[:hits[0].start()] + m["repl"] + text[hits[0].end():])
    return None


def run_tests(tree: Path, nodes, series: str, timeout: float) -> tuple[bool, str]:
    """(passed, pytest's summary line) of the nodes in the scratch tree; passed is None when pytest
    found no such test (exit 4 or 5)."""
    try:
        r = subprocess.run(["./ssmc", "test", "--series", series, *nodes, "-x", "-q"],
                           cwd=tree, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout:g} s"
    text = (r.stdout + r.stderr).splitlines()
    lines = [ln for ln in text if re.search(r"\d+ (passed|failed|error)", ln) or "no tests ran" in ln]
    summary = lines[-1].strip() if lines else f"exit {r.returncode}"
    why = [ln for ln in text if ln.startswith("E ")]
    if why:                              # the first line pytest marks "E": which assertion failed
        summary += ": " + why[0][1:].strip().replace("|", "/")[:160]
    if r.returncode in (4, 5) or "no tests ran" in summary or "ERROR: not found" in r.stdout + r.stderr:
        return None, summary             # pytest: no such node / nothing collected (./ssmc makes 5 a 1)
    return r.returncode == 0, summary


def scratch_tree(tmp: Path) -> Path:
    tree = tmp / ROOT.name
    _run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tree), "HEAD"], ROOT)
    for venv in (".venv", ".venv-lts"):
        src = ROOT / venv
        if src.exists():
            (tree / venv).symlink_to(src.resolve())
    shared = ROOT.parent / "shared"
    if shared.exists():
        (tmp / "shared").symlink_to(shared.resolve())
    return tree


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--list", action="store_true", help="print the mutations and exit")
    ap.add_argument("--only", nargs="+", metavar="ID", help="run only these mutation ids")
    ap.add_argument("--series", choices=("current", "lts"), default="current")
    ap.add_argument("--skip-slow", action="store_true", help="leave out the mutations marked slow (tiled render)")
    ap.add_argument("--no-baseline", action="store_true", help="do not run the unmutated tests first")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per test run")
    ap.add_argument("--json", type=Path, help="also write the table as JSON here")
    ap.add_argument("--old", metavar="REF", help="also run each mutation against the test files as they are "
                    "at git REF (e.g. main): shows which mutations the tests before this work let through")
    args = ap.parse_args(argv)
    known = {m["id"] for m in MUTATIONS}
    if args.only and set(args.only) - known:
        print(f"mutation_check: unknown id(s) {sorted(set(args.only) - known)}; known: {sorted(known)}", file=sys.stderr)
        return 2
    todo = [m for m in MUTATIONS if (not args.only or m["id"] in args.only) and not (args.skip_slow and m.get("slow"))]
    if args.list:
        for m in todo:
            print(f"{m['id']}: {m['file']}: {m.get('find', '(new file)')!r} -> {m['repl']!r}\n    "
                  f"{' '.join(m['tests'])}\n    {m['why']}")
        return 0
    rows, base = [], {}
    tmp = Path(tempfile.mkdtemp(prefix="ssmc-mutation-"))
    tree = None
    try:
        tree = scratch_tree(tmp)
        print(f"scratch copy of HEAD {_run(['git', 'rev-parse', '--short', 'HEAD'], ROOT).stdout.strip()} "
              f"in {tree}; series {args.series}", flush=True)
        if not args.no_baseline:
            for node in dict.fromkeys(n for m in todo for n in m["tests"]):
                t0 = time.time()
                ok, summary = run_tests(tree, [node], args.series, args.timeout)
                base[node] = bool(ok)
                print(f"baseline {'passes' if ok else 'FAILS'}: {node} ({summary}, {time.time() - t0:.0f} s)", flush=True)
        for m in todo:
            why_not = apply(tree, m)
            if why_not:
                rows.append(dict(id=m["id"], file=m["file"], test=" ".join(m["tests"]), result="NOT APPLIED",
                                 detail=why_not))
            else:
                t0 = time.time()
                ok, summary = run_tests(tree, m["tests"], args.series, args.timeout)
                rows.append(dict(id=m["id"], file=m["file"], test=" ".join(m["tests"]),
                                 result="NO SUCH TEST" if ok is None else "SURVIVED" if ok else "FAILED as expected",
                                 detail=summary,
                                 seconds=round(time.time() - t0, 1)))
                if args.old:
                    files = sorted({n.split("::")[0] for n in m["tests"]})
                    have = _run(["git", "checkout", args.old, "--", *files], tree, check=False).returncode == 0
                    old_ok, old_summary = run_tests(tree, m["tests"], args.series, args.timeout) if have else \
                        (None, f"not at {args.old}")
                    rows[-1]["old_tests"] = ("n/a" if old_ok is None else "pass (let it through)" if old_ok
                                             else "fail") + f" ({old_summary})"
            _run(["git", "checkout", "HEAD", "--", "."], tree)
            _run(["git", "clean", "-fdq"], tree)
            print(f"{rows[-1]['id']}: {rows[-1]['result']} ({rows[-1]['detail']})", flush=True)
    finally:
        if tree is not None:
            _run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], ROOT, check=False)
        shutil.rmtree(tmp, ignore_errors=True)
        _run(["git", "-C", str(ROOT), "worktree", "prune"], ROOT, check=False)
    print()
    old = f" | tests at {args.old}" if args.old else ""
    print(f"| mutation | file | test | result{old} |\n|---|---|---|---|{'---|' if args.old else ''}")
    for r in rows:
        extra = f" | {r.get('old_tests', '')}" if args.old else ""
        print(f"| {r['id']} | {r['file']} | {r['test']} | {r['result']} ({r['detail']}){extra} |")
    bad_base = [n for n, ok in base.items() if not ok]
    if bad_base:
        print(f"baseline failed (results for these mean nothing): {bad_base}")
    if args.json:
        if args.json.exists():          # never over a file this run did not make
            print(f"mutation_check: {args.json} exists; table not written", file=sys.stderr)
            return 2
        args.json.write_text(json.dumps({"series": args.series, "baseline": base, "rows": rows}, indent=1) + "\n")
    return 0 if rows and all(r["result"] == "FAILED as expected" for r in rows) and not bad_base else 1


if __name__ == "__main__":
    sys.exit(main())

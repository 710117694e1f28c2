"""Benchmarks record how their numbers were made, and tests never skip a pinned dependency.

- Every benchmarks/bench_*.py writes its results JSON through benchlib.write_results, which adds the
  commit, the command line, the machine and the versions (issue #26 item 4: "results JSON files do
  not record the commit that made them (a stale table cannot be seen)").
- No test uses pytest.importorskip on a pinned dependency: a broken environment must fail, not skip.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks"

#: writes of a JSON file that bypass benchlib (the results' provenance would be missing)
_BYPASS = [re.compile(p) for p in (r"\batomic_write_json\(", r"write_text\(\s*json\.dumps",
                                   r"atomic_write_text\([^\n]*\.json[^\n]*json\.dumps", r"json\.dump\(")]
#: the one JSON a benchmark writes that is not a results file: the method table the core reads
_ALLOWED = {("bench_pareto.py", "atomic_write_text(BOUNDS_FILE")}


def _scripts():
    return sorted(BENCH.glob("bench_*.py"))


@pytest.mark.parametrize("script", _scripts(), ids=lambda p: p.name)
def test_every_benchmark_writes_results_through_benchlib(script):
    text = script.read_text()
    for pat in _BYPASS:
        for m in pat.finditer(text):
            line = text[text.rfind("\n", 0, m.start()) + 1:text.find("\n", m.start())]
            if any(script.name == f and a in line for f, a in _ALLOWED):
                continue
            pytest.fail(f"{script.name}: writes JSON without benchlib.write_results: {line.strip()}")
    if "results" in text and ".json" in text:
        assert "write_results(" in text, f"{script.name} writes results but not through write_results"


def test_the_bypass_check_catches_a_plain_write(tmp_path):
    # the check above must be able to fail: the pre-#26 form of bench_fit's write is caught
    old = '(OUT / f"{stem}.json").write_text(json.dumps({"meta": meta}, indent=1) + "\\n")'
    assert any(p.search(old) for p in _BYPASS)
    assert any(p.search('atomic_write_json(OUT / "bench_render.json", res)') for p in _BYPASS)


def _git_head():
    r = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 else None


def test_write_results_stamps_commit_command_and_machine(tmp_path):
    code = ("import sys; sys.path.insert(0, %r); import benchlib, math, numpy as np;"
            "benchlib.write_results(%r, {'x': float('nan'), 'y': np.float32(2.5), 'z': [math.inf, 1]})"
            % (str(BENCH), str(tmp_path / "r.json")))
    subprocess.run([sys.executable, "-c", code, "--quick"], check=True, cwd=ROOT)
    doc = json.loads((tmp_path / "r.json").read_text(),
                     parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert doc["x"] is None and doc["y"] == 2.5 and doc["z"] == [None, 1]
    prov = doc["provenance"]
    assert prov["commit"] == _git_head() and re.fullmatch(r"[0-9a-f]{40}", prov["commit"] or "")
    assert isinstance(prov["dirty"], bool)
    assert prov["command"].startswith("python ") and prov["command"].endswith("--quick")
    assert prov["machine"]["cpus"] >= 1 and prov["versions"]["python"] == "%d.%d.%d" % sys.version_info[:3]
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", prov["date_utc"])


def test_write_results_refuses_a_non_object(tmp_path):
    sys.path.insert(0, str(BENCH))
    try:
        import benchlib
    finally:
        sys.path.remove(str(BENCH))
    with pytest.raises(TypeError):
        benchlib.write_results(tmp_path / "r.json", [1, 2])
    assert not (tmp_path / "r.json").exists()


def _pinned():
    names = set()
    for req in (ROOT / "requirements").glob("*.txt"):
        for line in req.read_text().splitlines():
            s = line.split("#", 1)[0].strip()
            if "==" in s:
                names.add(s.split("==")[0].strip().lower().replace("-", "_"))
    return names | {"pil"}  # pillow imports as PIL


def test_no_importorskip_of_a_pinned_dependency():
    pinned = _pinned()
    found = []
    for f in sorted((ROOT / "tests").rglob("*.py")):
        for m in re.finditer(r"importorskip\(\s*['\"]([\w.]+)['\"]", f.read_text()):
            if m.group(1).split(".")[0].lower() in pinned:
                found.append(f"{f.relative_to(ROOT)}: importorskip({m.group(1)!r})")
    assert not found, "pinned dependencies must be imported plainly (a missing one fails): " + "; ".join(found)

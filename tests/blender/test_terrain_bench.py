"""The terrain benchmark script runs end to end (tiny sizes; numbers are not asserted: speed
claims live in benchmarks/results, never in tests)."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_terrain_smoke(tmp_path):
    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_terrain.py"), "--sizes", "64",
                        "--compare-max", "64", "--nodata-fraction", "0.2", "--nodata-layout", "lakes",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(out.read_text())
    assert {x["mode"] for x in d["results"]} == {"nodes", "arrays", "legacy"}
    assert all(x["peak_rss_bytes"] > 0 and x["faces"] > 0 for x in d["results"])
    assert out.with_suffix(".png").is_file() and "bench_terrain.py" in d["meta"]["command"]

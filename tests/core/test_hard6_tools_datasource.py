"""Hardening round 6, item 6: tools/extract_astm_g173.py goes through tools/datasource.py (it had
its own copy of the boilerplate: locating pvlib's file, hashing it, argparse, the atomic write),
and its output stays byte-identical to the shipped ssmc_addon/data/astm_g173.csv (pvlib is a
pinned test dependency of both series)."""
import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "extract_astm_g173.py"
SHIPPED = ROOT / "ssmc_addon" / "data" / "astm_g173.csv"


def test_hard6_astm_extraction_is_byte_identical_through_datasource(tmp_path):
    import pvlib
    out = tmp_path / "g173.csv"
    r = subprocess.run([sys.executable, str(TOOL), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == SHIPPED.read_bytes()
    # the provenance in the header is that of pvlib's file, hashed here independently
    src = Path(pvlib.__file__).resolve().parent / "data" / "ASTMG173.csv"
    assert f"pvlib-python {pvlib.__version__} data/ASTMG173.csv, sha256 {hashlib.sha256(src.read_bytes()).hexdigest()}" \
        in out.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g173.csv"]      # no temporary left


def test_hard6_astm_tool_has_no_copy_of_the_datasource_boilerplate():
    text = TOOL.read_text()
    assert "from datasource import" in text
    for copy in ("hashlib", "argparse", "atomic_write_text", "import pvlib", "sys.path.insert(0, str(ROOT))"):
        assert copy not in text, copy

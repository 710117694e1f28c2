"""`python -m ssmc_addon realtime`: text and JSON output, the docs table, bad input (exit 2)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ssmc_addon.core.shading import realtime as rt

pytestmark = pytest.mark.core
ROOT = Path(__file__).resolve().parents[2]


def _run(*args):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "realtime", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_text_and_json():
    p = _run("8")
    assert p.returncode == 0, p.stderr
    for word in ("paper mapping", "Phong least-squares fit", "Principled fit", "gamma step", "hot spot"):
        assert word in p.stdout
    j = _run("8", "--json", "--gamma", "1")
    r = json.loads(j.stdout)
    assert r["code"] == 8 and r["mapped"]["zeta"] == pytest.approx(3.0 / 0.34)
    assert max(r["gamma_step"]["max_err_dn"]) < 1e-9          # gamma 1: the linearisation is exact


@pytest.mark.parametrize("args, field", [(("8", "--sun", "95"), "--sun"), (("8", "--gamma", "0"), "--gamma"),
                                         (("8", "--i-sat", "-1"), "--i-sat"), (("99999",), "code"),
                                         ((), "CODE"), (("8", "--table", "x.md"), "--table")])
def test_bad_input_exit_2(args, field):
    p = _run(*args)
    assert p.returncode == 2 and f"'{field}'" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_table_between_markers_and_refusal(tmp_path):
    doc = tmp_path / "rt.md"
    doc.write_text(f"# head\n\n{rt.TABLE_BEGIN}\nold\n{rt.TABLE_END}\n\ntail\n")
    p = _run("--table", str(doc))
    assert p.returncode == 0, p.stderr
    text = doc.read_text()
    assert text.startswith("# head") and text.rstrip().endswith("tail") and "old" not in text
    assert "| 902 | Test: strong backscatterer |" in text and "Eq. 4.3-1" in text
    plain = tmp_path / "notes.md"
    plain.write_text("mine\n")
    p = _run("--table", str(plain))
    assert p.returncode == 2 and plain.read_text() == "mine\n"


def test_docs_table_is_current():
    """docs/realtime.md holds the table the command makes now (regenerate: realtime --table docs/realtime.md)."""
    text = (ROOT / "docs" / "realtime.md").read_text()
    a, b = text.index(rt.TABLE_BEGIN), text.index(rt.TABLE_END) + len(rt.TABLE_END)
    from ssmc_addon.core.materials.library import load_library
    results = [rt.realtime_mapping(e) for e in sorted(load_library(include_bundled=True, env=False), key=lambda e: e.code)]
    assert text[a:b] == rt.markdown_table(results, "python -m ssmc_addon realtime --table docs/realtime.md").rstrip("\n")

"""benchmarks/benchlib's helpers the benchmark scripts share (median, pyplot, write_png): one
definition instead of a copy in each script."""
from __future__ import annotations

import struct
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
try:
    import benchlib
finally:
    sys.path.remove(str(ROOT / "benchmarks"))

pytestmark = pytest.mark.core


def test_median_is_the_middle_time_and_the_upper_middle_of_an_even_count():
    assert benchlib.median([3.0, 1.0, 2.0]) == 2.0
    assert benchlib.median([0.4, 0.1, 0.3, 0.2]) == 0.3        # a measured time, not (0.2 + 0.3) / 2
    assert benchlib.median([7.5]) == 7.5


def test_write_png_writes_the_figure_at_its_dpi_atomically(tmp_path):
    plt = benchlib.pyplot()
    import matplotlib
    assert matplotlib.get_backend().lower() == "agg"
    fig, ax = plt.subplots(figsize=(2.0, 1.0))                  # inches
    ax.plot([0, 1], [0, 1])
    out = benchlib.write_png(tmp_path / "f.png", fig, dpi=50)
    plt.close(fig)
    data = out.read_bytes()
    assert out == tmp_path / "f.png"
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert struct.unpack(">II", data[16:24]) == (100, 50)      # 2 in x 50 dpi, 1 in x 50 dpi (px)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]   # no temporary left beside it


#: scripts whose chart is not yet written through write_png (none left)
_NOT_YET: set = set()


@pytest.mark.parametrize("script", [p for p in sorted((ROOT / "benchmarks").glob("bench_*.py")) if p.name not in _NOT_YET],
                         ids=lambda p: p.name)
def test_every_benchmark_writes_its_chart_through_write_png(script):
    """A chart is written atomically by benchlib.write_png (house rule: writes are atomic, only our own
    pid-tagged temporaries): no fig.savefig straight to a file (a reader could see half a PNG), and no
    temporary of the script's own (a fixed '.NAME.tmp.png' + os.replace, as bench_render,
    bench_shaders and bench_deferred had)."""
    text = script.read_text()
    assert ".savefig(" not in text, f"{script.name} saves a figure itself; use benchlib.write_png"
    if "matplotlib" in text:
        assert "write_png(" in text, f"{script.name} draws a chart but does not write it with write_png"

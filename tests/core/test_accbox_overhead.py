"""core.render.accuracy.RENDER_OVERHEAD_SAMPLES (issue #27 round 9): refine_boxes' cost model (a
render's fixed cost in point samples' worth) is set from the committed measurement of the render path
the adaptive render uses since round 8 (inside blender.adaptive._hold), not from round 6's
measurement without it: `python benchmarks/bench_accuracy.py --overhead` ->
benchmarks/results/bench_accuracy_overhead.json. The line is refitted here from the committed
per-box medians by the closed-form least-squares formulas (not numpy.polyfit, which the benchmark
uses), and the constant must be its fixed cost over its per-sample cost rounded to the nearest 1000."""
import json
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.render import accuracy as A

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "bench_accuracy_overhead.json"


def _line(rows):
    """(intercept, slope) of render_cpu_s against point_samples: slope = S_xy / S_xx."""
    x = np.array([r["point_samples"] for r in rows], float)
    y = np.array([r["render_cpu_s"] for r in rows], float)
    slope = float(((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum())
    return float(y.mean() - slope * x.mean()), slope


def _doc():
    return json.loads(RESULTS.read_text())


def test_accbox_overhead_measured_inside_the_hold():
    doc = _doc()
    # the fit the constant comes from is the hold's; round 6's path measured beside it
    assert doc["paths"][0] == "hold" and "no_hold" in doc
    ks = sorted({r["k"] for r in doc["rows"]})
    assert ks == [2, 4, 8] and len(doc["rows"]) == 18
    assert all(len(r["render_cpu_s_all"]) == 5 and r["render_cpu_s"] == pytest.approx(np.median(r["render_cpu_s_all"]))
               for r in doc["rows"])


def test_accbox_overhead_constant_follows_the_hold_measurement():
    doc = _doc()
    a, b = _line(doc["rows"])
    assert a > 0 and b > 0
    assert doc["fit"]["fixed_cpu_s"] == pytest.approx(a, rel=1e-9)
    assert doc["fit"]["cpu_s_per_point_sample"] == pytest.approx(b, rel=1e-9)
    assert A.RENDER_OVERHEAD_SAMPLES == int(round(a / b, -3))
    # and the default of refine_boxes is that constant
    import inspect
    assert inspect.signature(A.refine_boxes).parameters["overhead_samples"].default == A.RENDER_OVERHEAD_SAMPLES


def test_accbox_overhead_hold_is_cheaper_per_render_than_round6_path():
    """The same sweeps, interleaved: the per-render fixed cost inside the hold is below the one
    without it (what the hold is for), so the constant fell with it."""
    doc = _doc()
    a_hold, b_hold = _line(doc["rows"])
    a_no, b_no = _line(doc["no_hold"]["rows"])
    assert a_hold < a_no
    assert A.RENDER_OVERHEAD_SAMPLES < int(round(a_no / b_no, -3))

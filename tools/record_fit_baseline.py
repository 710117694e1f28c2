"""Record the fits of the shared goniometer samples that tests/core/test_fit_unchanged.py compares with.

    python tools/record_fit_baseline.py [--commit REV] [--out FILE] [--check]

For each file in ../shared/data/gonio that the baseline names and each settings label (recommended8,
plain, hapke2002_theta: tests/core/data/fit_gonio_main_baseline.json "settings"), runs
``fitting.fit(read_measurements(file), FitSettings(**settings))`` and records names, values,
1-sigma (null where not finite), RMSE, diagnostic codes and the wall / CPU seconds of the fit.
The numbers go under "fits" when run with the current series' interpreter (Python 3.13, bpy 5.3
venv) and "fits_lts" with the LTS one (Python 3.11): numpy/scipy of the two series differ (up to
2.3e-3 in sigma on sp2's recommended fit). Run it once per series, e.g.

    .venv/bin/python tools/record_fit_baseline.py --commit 898b943
    .venv-lts/bin/python tools/record_fit_baseline.py --commit 898b943

``--commit REV`` fits with the ``ssmc_addon`` of git commit REV (extracted by ``git archive`` into a
private temporary folder and imported from there) instead of the working tree: the committed
baseline was recorded on main 898b943, before issue #15's speed work. ``--check`` writes nothing
and exits 1 when the recorded values, sigma or RMSE differ from the file by more than
test_fit_unchanged's 1e-3 by default, ``--rel``); the timings are not compared (the committed
ones were taken on a loaded machine). Measured on this project's 2-core machine (2026-12-24),
fitting with 898b943 against the committed file: values within 1.5e-4 relative and sigma within
1.5e-4, except sp2's recommended fit (the azimuth offset on the hot-spot cusp, ill-conditioned),
whose sigma moves by 2.3e-3 (current series) / 9.4e-4 (LTS) with the CPU's BLAS code path: the
baseline is reproducible only to that level for that one case.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / "tests" / "core" / "data" / "fit_gonio_main_baseline.json"
GONIO = ROOT.parent / "shared" / "data" / "gonio"


def _import_ssmc(commit: str | None, tmp: Path):
    """The ssmc_addon package of the working tree, or of git commit ``commit`` (extracted into tmp)."""
    root = ROOT
    if commit:
        data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit, "ssmc_addon"],
                              capture_output=True, check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            tar.extractall(tmp, filter="data")
        root = tmp
    sys.path.insert(0, str(root))
    from ssmc_addon.core.fit import fitting
    from ssmc_addon.core.fit.measurements import read_measurements
    if hasattr(fitting, "AT_BOUND_FRACTION"):
        # main's at-bound rule (1e-4 of the range), as test_fit_unchanged patches it: issue #15
        # changed it to 0.1% on purpose, which takes sp2's b0 out of the covariance
        fitting.AT_BOUND_FRACTION = 1e-4
    assert Path(fitting.__file__).resolve().is_relative_to(root.resolve()), fitting.__file__
    return fitting, read_measurements




def _flat(x):
    return list(x) if isinstance(x, list) else [x]


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def record(fitting, read_measurements, files, settings) -> dict:
    fits = {}
    for fname in files:
        meas = read_measurements(GONIO / fname)
        fits[fname] = {}
        for label, kw in settings.items():
            w0, c0 = time.perf_counter(), time.process_time()
            res = fitting.fit(meas, fitting.FitSettings(**kw))
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            fits[fname][label] = {
                "names": list(res.names), "values": [float(v) for v in res.values],
                "sigma": [_num(s) for s in res.sigma], "rmse": float(res.rmse),
                "diagnostics": [d.code for d in res.diagnostics],
                "main_wall_s": round(wall, 3), "main_cpu_s": round(cpu, 3)}
            print(f"{fname} {label}: rmse {res.rmse:.6g} ({wall:.1f} s)", flush=True)
    return fits


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--commit", help="fit with the ssmc_addon of this git commit (default: the working tree)")
    ap.add_argument("--out", type=Path, default=BASELINE, help=f"baseline JSON (default {BASELINE.relative_to(ROOT)})")
    ap.add_argument("--check", action="store_true", help="compare with the file instead of writing it")
    ap.add_argument("--rel", type=float, default=1e-3, help="--check: relative difference allowed (default 1e-3)")
    a = ap.parse_args(argv)
    doc = json.loads(a.out.read_text())
    key = "fits" if sys.version_info[:2] >= (3, 13) else "fits_lts"
    with tempfile.TemporaryDirectory(prefix="ssmc_fit_baseline_") as tmp:
        fitting, read_measurements = _import_ssmc(a.commit, Path(tmp))
        fits = record(fitting, read_measurements, list(doc[key]), doc["settings"])
    if a.check:
        worst, bad = 0.0, []
        for f, d in fits.items():
            for lab, r in d.items():
                ref = doc[key][f][lab]
                if r["names"] != ref["names"]:
                    bad.append(f"{f} {lab}: parameters {r['names']} != {ref['names']}")
                    continue
                for k in ("values", "sigma", "rmse"):
                    got, want = _flat(r[k]), _flat(ref[k])
                    if [g is None for g in got] != [w is None for w in want]:
                        bad.append(f"{f} {lab} {k}: finite entries differ")
                        continue
                    rel = max((abs(g - w) / max(abs(w), 1e-12) for g, w in zip(got, want) if w is not None),
                              default=0.0)
                    worst = max(worst, rel)
                    if rel > a.rel:
                        bad.append(f"{f} {lab} {k}: {rel:.3g} relative")
        print(f"largest relative difference {worst:.3g} (allowed {a.rel:g})")
        print("baseline reproduced" if not bad else "differs: " + "; ".join(bad))
        return 1 if bad else 0
    doc[key] = fits
    if a.commit:
        doc["main_commit"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", a.commit],
                                            capture_output=True, text=True, check=True).stdout.strip()
    sys.path.insert(0, str(ROOT))
    from ssmc_addon.core.files.atomic import atomic_write_text
    atomic_write_text(a.out, json.dumps(doc, indent=1) + "\n")
    print(f"wrote {key} to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

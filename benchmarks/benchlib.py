"""benchlib: what every benchmark's results file records about how it was made.

`write_results(path, doc)` writes ``doc`` as JSON (atomically) with a ``provenance`` object added:
the git commit of the checkout and whether it had local changes, the command line that ran (as
``python benchmarks/<script> args``), the UTC date, the machine (platform, CPU count, 1-minute
load average at the end of the run), Python, numpy and, where loaded, bpy. A results file whose
commit is older than the code it describes is then visible as such (issue #26 item 4).
tests/core/test_structure_benchmarks.py checks that every benchmark writes its JSON through here.

Also shared by the scripts: `median(xs)` (the middle of the sorted times; of an even count the upper
middle one, a time that was measured, not a mean of two), `pyplot()` (matplotlib.pyplot on the
non-interactive Agg backend) and `write_png(path, fig, dpi=120)` (the figure as PNG, written
atomically).
"""
from __future__ import annotations

import io
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ssmc_addon.core.files.atomic import atomic_write_bytes, atomic_write_text  # noqa: E402

__all__ = ["median", "provenance", "pyplot", "write_png", "write_results"]


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True,
                             timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def provenance(argv: list[str] | None = None) -> dict:
    """How and where this run was made (commit, command, machine, versions, date)."""
    argv = list(sys.argv if argv is None else argv)
    script = Path(argv[0]) if argv else Path("?")
    try:
        script = script.resolve().relative_to(ROOT)
    except ValueError:
        pass
    status = _git("status", "--porcelain", "--untracked-files=no")
    try:
        load1 = round(os.getloadavg()[0], 2)
    except OSError:
        load1 = None
    import numpy
    versions = {"python": platform.python_version(), "numpy": numpy.__version__}
    bpy = sys.modules.get("bpy")
    if bpy is not None:
        versions["bpy"] = getattr(getattr(bpy, "app", None), "version_string", None)
    return {
        "commit": _git("rev-parse", "HEAD"),
        "dirty": None if status is None else bool(status),
        "command": " ".join(["python", str(script), *argv[1:]]),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": load1},
        "versions": versions,
    }


def _plain(x):
    """JSON-safe copy: numpy scalars/arrays as Python values, NaN/Inf as null (RFC 8259 has neither)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):
        return _plain(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if x is None or isinstance(x, (bool, int, str)):
        return x
    return str(x)


def write_results(path, doc, *, indent: int = 1) -> Path:
    """Write ``doc`` (a dict) to ``path`` as JSON with its ``provenance`` added; return the path.
    Non-finite numbers become null and other objects their str(), as the scripts' own dumps did."""
    if not isinstance(doc, dict):
        raise TypeError(f"benchmark results must be a JSON object, got {type(doc).__name__}")
    out = _plain(doc)
    out["provenance"] = provenance()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(out, indent=indent, ensure_ascii=False, allow_nan=False) + "\n")


def median(xs):
    """The middle value of the times `xs` once sorted (seconds in, seconds out); of an even count the
    upper of the two middle values (a time that was measured, not the mean of two)."""
    return sorted(xs)[len(xs) // 2]


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def write_png(path, fig, *, dpi: int = 120, **savefig_kw) -> Path:
    """Save the matplotlib figure `fig` as PNG (`dpi` dots per inch; other savefig options, e.g.
    facecolor, passed on) to `path`, atomically; return the path."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kw)
    return atomic_write_bytes(path, buf.getvalue())

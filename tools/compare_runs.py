"""Compare two render output folders bit for bit (issue #26: "the demo and the 224-band demo
bit-identical before and after").

    python tools/compare_runs.py DIR_A DIR_B [--root ROOT_A ROOT_B]

Compared:
- every OpenEXR file present in either folder: the same parts and channels, each channel's pixels
  bit for bit (NaNs included: the bytes are compared), and every header attribute; the
  `ssmc_metadata` attribute (render.json's copy) as JSON with the fields below ignored;
- every `*.json` (render.json, render.stac.json): as JSON, less IGNORED_FIELDS, the fields that
  record when and how long a run took and so must differ between two runs;
- every `*.png` (preview.png): the decoded pixels (Pillow), mode and size;
- every other file (the GeoTIFF, the ENVI cube and header): byte for byte.
`--root ROOT_A ROOT_B`: the two runs come from two checkouts (e.g. main in a scratch worktree and
a branch): a string starting with ROOT_A in A's JSON is compared as if it started with ROOT_B
(the scene file, DEM, class map and library file paths render.json records). Data files are read,
never executed; nothing is written.

Exit 0 when everything is identical, 1 with a per-file / per-channel report when anything
differs, 2 on bad arguments (a folder missing).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

#: JSON fields (dotted paths; [*] any list index, * any key) that record when and how long a run
#: took: they differ between any two runs of the same inputs and are not compared
IGNORED_FIELDS = (
    "created_utc",                    # render.json: when the file was made (UTC)
    "render.passes[*].seconds",       # render.json: wall time of each pass / step (s)
    "gis.seconds",                    # render.json: wall time of the GIS outputs (s)
    "gis.seconds_parts.*",            # render.json: their parts (s)
    "render.passes[*].raster.seconds",             # render.json, method raster: wall time (s)
    "render.passes[*].raster.*_seconds",           # render.json, method raster: its parts (s)
    "properties.created",             # render.stac.json: when the Item was made (UTC)
    "properties.updated",             # render.stac.json: when the Item was made (UTC)
)


def _flatten(x, path="", out=None):
    out = {} if out is None else out
    if isinstance(x, dict):
        if not x:
            out[path] = {}
        for k, v in x.items():
            _flatten(v, f"{path}.{k}" if path else str(k), out)
    elif isinstance(x, list):
        if not x:
            out[path] = []
        for i, v in enumerate(x):
            _flatten(v, f"{path}[{i}]", out)
    else:
        out[path] = x
    return out


def _pattern(pat: str):
    """IGNORED_FIELDS entry -> regex: [*] any list index, * one key."""
    rx = re.escape(pat).replace(r"\[\*\]", r"\[\d+\]").replace(r"\*", r"[^.\[]+")
    return re.compile(rx + r"\Z")


_IGNORED = [_pattern(p) for p in IGNORED_FIELDS]


def _ignored(path: str) -> bool:
    return any(rx.match(path) for rx in _IGNORED)


def _reroot(v, roots):
    if roots and isinstance(v, str) and v.startswith(roots[0]):
        return roots[1] + v[len(roots[0]):]
    return v


def compare_json(a_doc, b_doc, roots=None) -> list[str]:
    """Differences between two JSON documents, less IGNORED_FIELDS: one line per field."""
    fa, fb = _flatten(a_doc), _flatten(b_doc)
    out = []
    for k in sorted(set(fa) | set(fb)):
        if _ignored(k):
            continue
        if k not in fa or k not in fb:
            out.append(f"{k}: only in {'B' if k not in fa else 'A'}")
            continue
        va, vb = _reroot(fa[k], roots), fb[k]
        if type(va) is not type(vb) or va != vb:
            out.append(f"{k}: {str(va)[:80]!s} != {str(vb)[:80]!s}")
    return out


def _exr(path):
    import OpenEXR
    f = OpenEXR.File(str(path))
    parts = []
    for p in f.parts:
        chans = {name: np.asarray(ch.pixels) for name, ch in p.channels.items()}
        header = {k: v for k, v in p.header.items() if k != "channels"}
        parts.append((p.name(), chans, header))
    return parts


def _header_value(v):
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, (list, tuple)):
        return tuple(_header_value(x) for x in v)
    return repr(v)


def compare_exr(a, b, roots=None) -> tuple[list[str], int]:
    """(differences, number of channels compared) of two OpenEXR files."""
    pa, pb = _exr(a), _exr(b)
    out = []
    n = 0
    if len(pa) != len(pb):
        return [f"{len(pa)} parts != {len(pb)} parts"], 0
    for (na, ca, ha), (nb, cb, hb) in zip(pa, pb):
        where = f"part {na!r}" if na else "part 0"
        for name in sorted(set(ca) | set(cb)):
            if name not in ca or name not in cb:
                out.append(f"{where} channel {name}: only in {'B' if name not in ca else 'A'}")
                continue
            x, y = ca[name], cb[name]
            n += 1
            if x.dtype != y.dtype or x.shape != y.shape:
                out.append(f"{where} channel {name}: {x.dtype} {x.shape} != {y.dtype} {y.shape}")
            elif x.tobytes() != y.tobytes():
                neq = ~((x == y) | (np.isnan(x) & np.isnan(y))) if x.dtype.kind == "f" else x != y
                d = np.abs(x.astype(np.float64) - y.astype(np.float64))
                out.append(f"{where} channel {name}: {int(np.count_nonzero(neq))} of {x.size} px differ, "
                           f"max |A - B| {float(np.nanmax(np.where(neq, d, 0.0))):.3g}")
        for k in sorted(set(ha) | set(hb)):
            if k not in ha or k not in hb:
                out.append(f"{where} header {k}: only in {'B' if k not in ha else 'A'}")
            elif k == "ssmc_metadata":
                out += [f"{where} header ssmc_metadata.{d}"
                        for d in compare_json(json.loads(ha[k]), json.loads(hb[k]), roots)]
            elif _header_value(ha[k]) != _header_value(hb[k]):
                out.append(f"{where} header {k}: {str(ha[k])[:60]} != {str(hb[k])[:60]}")
    return out, n


def compare_png(a, b) -> list[str]:
    from PIL import Image
    with Image.open(a) as ia, Image.open(b) as ib:
        if ia.mode != ib.mode or ia.size != ib.size:
            return [f"{ia.mode} {ia.size} != {ib.mode} {ib.size}"]
        x, y = np.asarray(ia), np.asarray(ib)
    if x.tobytes() != y.tobytes():
        return [f"{int(np.count_nonzero(np.any(x != y, axis=-1) if x.ndim == 3 else x != y))} px differ"]
    return []


def compare_dirs(a: Path, b: Path, roots=None, stream=sys.stdout) -> bool:
    names = sorted({p.name for p in a.iterdir() if p.is_file()} | {p.name for p in b.iterdir() if p.is_file()})
    same = True
    for name in names:
        fa, fb = a / name, b / name
        if not fa.is_file() or not fb.is_file():
            print(f"{name}: only in {'B' if not fa.is_file() else 'A'}", file=stream)
            same = False
            continue
        if name.endswith(".exr"):
            diffs, n = compare_exr(fa, fb, roots)
            what = f"{n} channels bit-identical" if not diffs else f"{n} channels compared"
        elif name.endswith(".json"):
            diffs = compare_json(json.loads(fa.read_text()), json.loads(fb.read_text()), roots)
            what = "identical less " + ", ".join(IGNORED_FIELDS)
        elif name.endswith(".png"):
            diffs = compare_png(fa, fb)
            what = "pixels identical"
        else:
            diffs = [] if fa.read_bytes() == fb.read_bytes() else ["bytes differ"]
            what = "bytes identical"
        if diffs:
            same = False
            print(f"{name}: DIFFERS", file=stream)
            for d in diffs:
                print(f"  {d}", file=stream)
        else:
            print(f"{name}: {what}", file=stream)
    return same


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="first output folder")
    ap.add_argument("b", type=Path, help="second output folder")
    ap.add_argument("--root", nargs=2, metavar=("ROOT_A", "ROOT_B"), default=None,
                    help="compare paths under ROOT_A in A as the same paths under ROOT_B in B")
    args = ap.parse_args(argv)
    for d in (args.a, args.b):
        if not d.is_dir():
            print(f"compare_runs: {d}: not a folder", file=sys.stderr)
            return 2
    same = compare_dirs(args.a, args.b, args.root)
    print("compare_runs: identical" if same else "compare_runs: DIFFERENT")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())

"""Library browser support without Blender: thumbnail cache keys, the cache folder, search and
class filter, per-code face counts, and the viewport display colour of an entry.

- ``RECIPE``: how a thumbnail is rendered (``blender.previews``): a unit sphere seen by an
  orthographic camera from the zenith (view direction +Z), one Sun lamp at ``sun_zenith_deg``
  from the view towards azimuth ``sun_azimuth_deg`` (so the sphere shows every incidence and
  emission angle and phase angles 0 .. 180 - 35 deg), black world, direct sun only, the preview
  bands ``PREVIEW_BANDS`` (R, G, B = 0.65, 0.55, 0.45 um, 0.05 um wide) with J = pi W m^-2 um^-1
  per band, so a pixel value is J r = pi r: the reflectance factor times mu0 (a white Lambertian
  sphere shows mu0), written as an 8-bit sRGB PNG (Standard view transform).
- ``entry_hash(entry)``: sha256 (hex) of the entry's normalised document, the recipe and the
  shader declaration (nodes/groups/*.ssmc), so a thumbnail is rebuilt when the entry, the recipe
  or the shader program changes.
- ``cache_dir()``: ``$SSMC_PREVIEW_CACHE`` if set, else the user's cache folder
  (``%LOCALAPPDATA%`` on Windows, ``~/Library/Caches`` on macOS, ``$XDG_CACHE_HOME`` or
  ``~/.cache`` elsewhere) ``/ssmc/previews``. ``thumbnail_path(folder, entry)`` =
  ``<code:05d>_<hash 16 hex>.png`` inside it (a plain file name; entries never choose the folder).
- ``filter_entries(entries, search, klass)``: case-insensitive; ``search`` matches the code
  (as digits), the name or the class; ``klass`` "ALL" or one of library_schema.CLASSES.
- ``code_counts(codes)``: [(code, faces)] sorted by code (numpy bincount over the face codes).
- ``viewport_rgb(entry)``: the entry's directional-hemispherical reflectance r_h(mu0) (albedo,
  dimensionless, notes §2) in the preview bands at mu0 = cos 45 deg: the Material Preview colour
  until the real-time material (issue #17) replaces it.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

from ..files.paths import NODES_DIR

PREVIEW_BANDS = (("R", 0.65), ("G", 0.55), ("B", 0.45))   # band centres (um) for previews
PREVIEW_BAND_WIDTH_UM = 0.05
PREVIEW_J = float(np.pi)          # W m^-2 um^-1 per band: pixel = pi r (reflectance factor x mu0)
RECIPE = {"version": 1, "size_px": 64, "samples": 4, "geometry": "uv-sphere r=1 (64 x 32 segments, smooth)",
          "view": "orthographic, from +Z", "sun_zenith_deg": 35.0, "sun_azimuth_deg": 135.0,
          "j": PREVIEW_J, "bands_um": [c for _, c in PREVIEW_BANDS], "method": "svm", "h_function": "exact",
          "output": "png 8-bit sRGB RGBA (Standard view transform), transparent background"}
VIEWPORT_MU0 = float(np.cos(np.radians(45.0)))
ENV_CACHE = "SSMC_PREVIEW_CACHE"


def preview_bandset():
    """The three preview bands (R, G, B) as a core.physics.spectral.BandSet."""
    from ..physics.spectral import Band, BandSet
    return BandSet([Band(n, c, PREVIEW_BAND_WIDTH_UM) for n, c in PREVIEW_BANDS], name="SSMC preview RGB")


@functools.lru_cache(maxsize=1)
def _shader_digest() -> str:
    h = hashlib.sha256()
    for f in sorted((NODES_DIR / "groups").glob("*.ssmc")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def entry_hash(entry, recipe: dict | None = None) -> str:
    """Content hash (sha256 hex) of the entry's document + thumbnail recipe + shader declaration."""
    doc = {"entry": entry.data, "recipe": recipe or RECIPE, "shader": _shader_digest()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def cache_dir(env=None) -> Path:
    """The thumbnail cache folder (see module doc); not created here."""
    env = os.environ if env is None else env
    if env.get(ENV_CACHE, "").strip():
        return Path(env[ENV_CACHE]).expanduser()
    if sys.platform.startswith("win") and env.get("LOCALAPPDATA"):
        base = Path(env["LOCALAPPDATA"])
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path(env.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "ssmc" / "previews"


def thumbnail_name(entry, digest: str | None = None) -> str:
    return f"{int(entry.code):05d}_{(digest or entry_hash(entry))[:16]}.png"


def thumbnail_path(folder, entry, digest: str | None = None) -> Path:
    return Path(folder) / thumbnail_name(entry, digest)


def stale_thumbnails(folder, entry, digest: str | None = None) -> list[Path]:
    """Thumbnails of this code under another hash (the entry changed): to be removed. Only names
    of the form `thumbnail_name` makes (``<code:05d>_<16 hex digits>.png``, regular files): the
    cache folder may be one the user chose ($SSMC_PREVIEW_CACHE), holding their own
    ``00004_holiday.png``, which is never touched."""
    keep = thumbnail_name(entry, digest)
    ours = re.compile(rf"{int(entry.code):05d}_[0-9a-f]{{16}}\.png")
    return sorted(p for p in Path(folder).glob(f"{int(entry.code):05d}_*.png")
                  if p.name != keep and ours.fullmatch(p.name) and p.is_file() and not p.is_symlink())


def filter_entries(entries, search: str = "", klass: str = "ALL") -> list:
    """Entries sorted by code whose code, name or class contains ``search`` (case-insensitive),
    restricted to class ``klass`` unless it is "ALL"."""
    s = (search or "").strip().lower()
    out = []
    for e in sorted(entries, key=lambda e: e.code):
        if klass and klass != "ALL" and e.klass != klass:
            continue
        if s and not (s in str(e.code) or s in e.name.lower() or s in e.klass.lower()):
            continue
        out.append(e)
    return out


def code_counts(codes) -> list[tuple[int, int]]:
    """[(code, number of faces)] for every code present, sorted by code (negative codes, i.e. a
    face without an SSMC material, are counted under -1)."""
    c = np.asarray(codes, dtype=np.int64).ravel()
    if c.size == 0:
        return []
    neg = int(np.count_nonzero(c < 0))
    pos = c[c >= 0]
    out = [(-1, neg)] if neg else []
    if pos.size:
        counts = np.bincount(pos) if pos.max() < 1_000_000 else None
        if counts is not None:
            out += [(int(k), int(n)) for k, n in enumerate(counts) if n]
        else:
            u, n = np.unique(pos, return_counts=True)
            out += [(int(k), int(m)) for k, m in zip(u, n)]
    return out


def viewport_rgb(entry, mu0: float = VIEWPORT_MU0) -> tuple[float, float, float]:
    """r_h(mu0) (directional-hemispherical reflectance, dimensionless; hapke.directional_hemispherical_r,
    notes §2) in the R, G, B preview bands, clipped to [0, 1]."""
    from ..physics.hapke import directional_hemispherical_r
    rh = directional_hemispherical_r(entry.params(preview_bandset()), np.array([mu0]), n_mu=24, n_psi=24)
    return tuple(float(x) for x in np.clip(np.asarray(rh).reshape(-1)[:3], 0.0, 1.0))

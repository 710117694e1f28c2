"""One Cycles render to a multilayer EXR, its passes read back as numpy, and progress reporting:
the Cycles primitives every render method executes (blender.render's per-pass method,
blender.deferred's buffer render, blender.rungs' cheap rungs, blender.adaptive).

`render_still_to(scene, path)` renders once and writes the multilayer float EXR `path` (the
artist's output settings restored); `read_pass_exr(path)` reads its Combined, Normal, Position
and Material Index passes with the OpenEXR package (the pass names bpy 4.5 and 5.x write);
`quiet()` silences Cycles' per-tile stdout; `Progress` prints "... (elapsed, remaining)" lines
and drives `wm.progress_*` when a window manager is there. No render planning here (the plan is
core.render.renderplan).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np


class Progress:
    """Terminal + Blender progress for n steps."""

    def __init__(self, n: int, callback=None, stream=None, label="ssmc render"):
        self.n = max(int(n), 1)
        self.t0 = time.perf_counter()
        self.callback = callback
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.wm = None
        try:
            import bpy
            wm = bpy.context.window_manager
            if wm is not None and bpy.context.window is not None:
                wm.progress_begin(0, self.n)
                self.wm = wm
        except Exception:  # no window manager (background bpy module): terminal only
            self.wm = None

    def step(self, k: int, message: str):
        """Report that step k (0-based) is starting."""
        el = time.perf_counter() - self.t0
        rem = "?" if k == 0 else f"{el / k * (self.n - k):.1f} s"
        print(f"{self.label}: {message} (elapsed {el:.1f} s, remaining {rem})", file=self.stream, flush=True)
        if self.wm is not None:
            self.wm.progress_update(k)
        if self.callback is not None:
            self.callback(k / self.n, message)

    def end(self, message: str = "done"):
        el = time.perf_counter() - self.t0
        print(f"{self.label}: {message} in {el:.1f} s", file=self.stream, flush=True)
        if self.wm is not None:
            self.wm.progress_end()
            self.wm = None
        if self.callback is not None:
            self.callback(1.0, message)


def read_pass_exr(path, aovs=()):
    """{'combined': (ny,nx,4), 'normal': (ny,nx,3), 'position': (ny,nx,3), 'index': (ny,nx)} from a
    Cycles multilayer EXR (pass names as written by bpy 4.5 or 5.x); and per name in `aovs` that
    AOV's channels ((ny,nx,c) for a colour AOV's c channels, (ny,nx) for a value AOV)."""
    import OpenEXR
    f = OpenEXR.File(str(path))
    chans = {}
    for part in f.parts:
        for name, ch in part.channels.items():
            chans[name] = np.asarray(ch.pixels)
    out = {}

    def find(*suffixes):
        for s in suffixes:
            for k, v in chans.items():
                if k.endswith(s):
                    return v
        return None
    comb = find(".Combined")
    if comb is None:
        rgba = [find(f".Combined.{c}") for c in "RGBA"]
        comb = np.stack(rgba, axis=-1) if all(x is not None for x in rgba) else None
    if comb is None:
        raise RuntimeError(f"{path}: no Combined pass in {sorted(chans)}")
    out["combined"] = comb.astype(np.float64)
    for key, pas in (("normal", "Normal"), ("position", "Position")):
        xyz = [find(f".{pas}.{c}") for c in "XYZ"]
        if all(x is not None for x in xyz):
            out[key] = np.stack(xyz, axis=-1).astype(np.float64)
    idx = find(".IndexMA.X", ".Material Index.X", ".IndexMA", ".Material Index")
    if idx is not None:
        out["index"] = idx.astype(np.float64)
    for name in aovs:
        one = find(f".{name}")
        if one is not None:
            out[name] = one.astype(np.float64)
            continue
        cs = [c for c in (find(f".{name}.{c}") for c in "RGBA") if c is not None] or \
            [c for c in (find(f".{name}.{c}") for c in "XYZ") if c is not None]
        if not cs:
            raise RuntimeError(f"{path}: no AOV pass '{name}' in {sorted(chans)}")
        out[name] = (np.stack(cs, axis=-1) if len(cs) > 1 else cs[0]).astype(np.float64)
    return out


def render_still_to(scene, path, *, codec: str = "ZIP"):
    """Render the scene once and write the multilayer EXR `path` (all enabled passes; `codec`: the
    EXR compression, lossless either way -- "NONE" for a temporary file read back at once)."""
    import bpy
    from . import compat
    rs = scene.render
    fmt = rs.image_settings
    saved_fmt = [(a, getattr(fmt, a)) for a in ("media_type", "file_format", "color_mode", "color_depth",
                                                 "exr_codec") if hasattr(fmt, a)]
    saved = (rs.filepath, rs.use_file_extension)
    compat.set_format_multilayer_exr(fmt, color_depth="32", codec=codec)
    rs.filepath = str(path)
    rs.use_file_extension = False
    try:
        with quiet():
            bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:   # the artist's output settings come back (the operator renders in their scene)
        rs.filepath, rs.use_file_extension = saved
        for a, v in saved_fmt:
            try:
                setattr(fmt, a, v)
            except (TypeError, ValueError, AttributeError):
                pass
    if not os.path.exists(path):
        raise RuntimeError(f"Cycles did not write {path}")


class quiet:
    """Silence Cycles' per-tile stdout chatter (C-level fd 1) during a render."""

    def __enter__(self):
        if os.environ.get("SSMC_VERBOSE"):
            self.fd = None
            return self
        try:
            sys.stdout.flush()
            self.fd = os.dup(1)
            self.null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(self.null, 1)
        except OSError:
            self.fd = None
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.dup2(self.fd, 1)
            os.close(self.fd)
            os.close(self.null)
        return False

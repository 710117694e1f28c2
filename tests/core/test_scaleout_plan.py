"""Tiled renders, the bpy-free part (core.scale.scaleout; issue #19): windowed GeoTIFF reads, the plan
(grid, halo, content-hash keys) and the command's bad inputs (exit 2, nothing written)."""
import json
import math
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.scale import scaleout as S
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.terrain.rasters import read_geotiff, write_geotiff
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.errors import SSMCInputError
from tests.scaleout_scene import make_scene

A = (np.arange(37 * 53, dtype=np.float32).reshape(37, 53) * 0.25) - 100.0


@pytest.fixture(scope="module")
def rasters(tmp_path_factory):
    d = tmp_path_factory.mktemp("win")
    out = {}
    for name, tile in (("tiled", (16, 16)), ("strips", None)):
        p = d / f"{name}.tif"
        write_geotiff(p, A, x_ul=400000.0, y_ul=3000000.0, sx=2.0, sy=2.0, epsg=32615, tile=tile,
                      compression="zlib")
        out[name] = p
    return out


@settings(max_examples=40, deadline=None)
@given(r0=st.integers(0, 36), c0=st.integers(0, 52), h=st.integers(1, 37), w=st.integers(1, 53),
       kind=st.sampled_from(["tiled", "strips"]))
def test_window_equals_slice_of_full_read(rasters, r0, c0, h, w, kind):
    r1, c1 = min(37, r0 + h), min(53, c0 + w)
    win, g = read_geotiff(rasters[kind], window=(r0, r1, c0, c1))
    np.testing.assert_array_equal(win, A[r0:r1, c0:c1])
    assert g["extra"]["full_shape"] == [37, 53]


def test_dem_window_has_the_whole_files_frame(rasters):
    full = D.read_dem(rasters["tiled"])
    w = S.read_dem_window(rasters["tiled"], (5, 30, 7, 50))
    np.testing.assert_array_equal(w.elevation_m, full.elevation_m[5:30, 7:50])
    np.testing.assert_array_equal(w.xy()[0], full.xy()[0][5:30, 7:50])     # same local metres, bit for bit
    np.testing.assert_array_equal(w.xy()[1], full.xy()[1][5:30, 7:50])
    assert w.origin == full.origin and w.pixel_size_m == full.pixel_size_m


def test_bad_windows_are_input_errors(rasters):
    for win in ((0, 38, 0, 5), (3, 3, 0, 5), (0, 5, -1, 4)):
        with pytest.raises(SSMCInputError, match="window"):
            read_geotiff(rasters["tiled"], window=win)


def test_scan_is_bounded_and_exact(rasters):
    info = S.scan_dem(rasters["strips"], max_samples=53 * 4)       # 4 rows at a time
    assert info.shape == (37, 53) and info.z_range == (float(A.min()), float(A.max()))
    assert info.valid_box == (0, 37, 0, 53)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("scene"))


def test_plan_halo_grid_and_keys(scene):
    sc = load_scene(scene)
    plan = S.plan_tiles(sc, (2, 2))
    relief = plan.dem.z_range[1] - plan.dem.z_range[0]
    # the documented formula (docs/scaleout.md): max(shadow, sky search) + 2 DEM spacings
    shadow = relief / math.tan(math.radians(15.0))
    sky = relief / math.tan(math.asin(math.sqrt(0.01)))
    assert plan.halo_m == pytest.approx(max(shadow, sky) + 2.0, rel=1e-12)
    assert plan.grid == (2, 2) and plan.tile_px == (40, 40) and len(plan.tiles) == 4
    keys = [t.key for t in plan.tiles]
    assert len(set(keys)) == 4
    assert keys == [t.key for t in S.plan_tiles(load_scene(scene), (2, 2)).tiles]   # content keys: stable
    other = S.plan_tiles(load_scene(scene, overrides={"sun": {"elevation_deg": 20.0}}), (2, 2))
    assert not set(keys) & {t.key for t in other.tiles}                            # any input change: new keys
    # every tile's DEM window covers its ground plus the halo (clipped at the DEM's edges)
    for t in plan.tiles:
        r0, r1, c0, c1 = t.window
        col0, row0, w, h = t.px
        assert c0 <= max(0, col0 - math.floor(plan.halo_m)) and c1 >= min(80, col0 + w + math.floor(plan.halo_m))
        assert r0 <= max(0, row0 - math.floor(plan.halo_m)) and r1 >= min(80, row0 + h + math.floor(plan.halo_m))
    assert S.plan_tiles(load_scene(scene), "AUTO").grid == (1, 1)       # 80 px fit one AUTO tile


def test_auto_grid():
    assert S._auto_grid(80, 80, 26.0) == (1, 1)
    assert S._auto_grid(4096, 3000, 26.0) == (4, 3)            # 1024 x 1000 px tiles
    assert S._auto_grid(4099, 2048, 26.0) == (1, 2)            # 4099 is prime: one column
    assert S._auto_grid(4096, 4096, 1500.0) == (2, 2)          # tiles of 2048 px hold a 1500 px halo


def test_plan_refuses_bad_grids(scene):
    sc = load_scene(scene)
    with pytest.raises(SSMCInputError, match="does not divide"):
        S.plan_tiles(sc, (3, 2))
    with pytest.raises(SSMCInputError, match="halo .* is larger than a tile"):
        S.plan_tiles(sc, (4, 4))                         # 20 m tiles, 26 m halo
    for bad in ("0x2", "2x", "two", "2*2"):
        with pytest.raises(SSMCInputError, match="AUTO or NxM"):
            S.parse_tiles(bad)
    with pytest.raises(SSMCInputError, match="orthographic"):
        S.plan_tiles(load_scene(scene, overrides={"camera": {"projection": "perspective"}}), (2, 2))
    with pytest.raises(SSMCInputError, match="deferred method"):
        S.plan_tiles(load_scene(scene, overrides={"render": {"max_bounces": 1}}), (2, 2))
    with pytest.raises(SSMCInputError, match="nadir"):
        S.plan_tiles(load_scene(scene, overrides={"camera": {"view_zenith_deg": 10.0}}), (2, 2))


def _cli(*args, cwd, pre=""):
    env = dict(os.environ, PYTHONPATH=str(ROOT_DIR))
    code = pre + "import sys; from ssmc_addon.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=120)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("case", ["unreachable", "not_dividing", "halo_too_big", "no_distributed"])
def test_cli_bad_input_exit_2_nothing_written(scene, tmp_path, case):
    out = tmp_path / "out"
    args = ["render", str(scene), "--out", str(out)]
    pre = ""
    if case == "unreachable":
        args += ["--tiles", "2x2", "--scheduler", f"tcp://127.0.0.1:{_free_port()}"]
        want = "--scheduler"
    elif case == "not_dividing":
        args += ["--tiles", "3x2", "--local-workers", "1"]
        want = "does not divide"
    elif case == "halo_too_big":
        args += ["--tiles", "4x4", "--local-workers", "1"]
        want = "larger than a tile"
    else:
        args += ["--tiles", "2x2"]
        want = "optional package 'd"
        pre = ("import sys\nclass _Block:\n    def find_spec(self, name, path=None, target=None):\n"
               "        if name.split('.')[0] in ('dask', 'distributed'):\n"
               "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
               "sys.meta_path.insert(0, _Block())\n")
    p = _cli(*args, cwd=tmp_path, pre=pre)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1 and want in lines[0], p.stderr
    assert not out.exists()                              # nothing half-written


def test_scheduler_without_tiles_is_refused(scene, tmp_path):
    p = _cli("render", str(scene), "--out", str(tmp_path / "o"), "--local-workers", "2", cwd=tmp_path)
    assert p.returncode == 2 and "needs --tiles" in p.stderr and not (tmp_path / "o").exists()


def test_dem_budget_per_process(tmp_path):
    """A DEM 4x the per-process budget: the whole read is refused at that budget; the scan and
    every tile window of a 4 x 4 grid fit it (benchmarks/bench_scaleout.py renders it)."""
    scene = make_scene(tmp_path, n=160, relief=0.25)
    budget = 160 * 160 // 4
    with pytest.raises(SSMCInputError, match="budget|too large|exceeds|over"):
        D.read_dem(tmp_path / "dem.tif", max_samples=budget)
    plan = S.plan_tiles(load_scene(scene), (4, 4), max_dem_samples=budget)
    sizes = [(t.window[1] - t.window[0]) * (t.window[3] - t.window[2]) for t in plan.tiles]
    assert max(sizes) <= budget and plan.max_dem_samples == budget
    assert S.read_dem_window(tmp_path / "dem.tif", plan.tiles[5].window, max_samples=budget).shape
    with pytest.raises(SSMCInputError, match="over the DEM budget"):
        S.plan_tiles(load_scene(scene), (2, 2), max_dem_samples=budget)

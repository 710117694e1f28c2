"""Tiled render on a LocalCluster of 2 workers (issue #19): equal to the untiled render along the
seams (cast shadows crossing them), one worker killed by its PID mid-run, every tile exactly once,
a re-run skips finished tiles, the mosaic GeoTIFF is tiled, compressed and georeferenced.

Tolerance 1e-4 relative (the issue's): the tiles render the same point samples of the same mesh
vertices with the same horizon search, so only float32 ray-origin rounding could differ (measured:
bit-identical)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from tests.scaleout_scene import make_scene, progress_runs, run_killing_one_worker

import distributed  # noqa: F401  (pinned test dependency: missing fails, never skips)
import psutil  # noqa: F401  (pinned test dependency: tests.scaleout_scene.tile_processes)

pytestmark = pytest.mark.slow
N = 80


def _cmd(scene, out, *extra):
    return [sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out), *extra]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT_DIR))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiles")
    # the tiled path renders with the deferred method; so must the untiled render it is compared with
    # ("auto" would choose the raster method: the camera's pixels are the DEM's posts)
    scene = make_scene(d, extra='method = "deferred"\n')
    full = subprocess.run(_cmd(scene, d / "full"), capture_output=True, text=True, env=_env(), timeout=300)
    assert full.returncode == 0, full.stderr
    out = d / "tiled"
    job, killed, killed_key = run_killing_one_worker(_cmd(scene, out, "--tiles", "2x2", "--local-workers", "2"),
                                                     out, _env())
    stderr = job.stderr
    assert job.returncode == 0, stderr
    assert killed is not None, "no tile process was seen to kill"
    [(first_name, first)] = progress_runs(out)
    first_bytes = (out / "tiles" / "progress" / first_name).read_bytes()
    rerun = subprocess.run(_cmd(scene, out, "--tiles", "2x2", "--local-workers", "2"), capture_output=True,
                           text=True, env=_env(), timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    return {"dir": d, "full": d / "full", "tiled": out, "stderr": stderr, "killed": killed, "killed_key": killed_key, "first": first,
            "rerun": rerun.stderr, "first_name": first_name, "first_bytes": first_bytes}


def test_tiled_equals_untiled_along_seams_with_shadows(runs):
    a, _h, _m = read_exr(runs["full"] / "radiance.exr")
    b, _h, meta = read_exr(runs["tiled"] / "radiance.exr")
    assert sorted(a) == sorted(b)
    seam = np.zeros((N, N), bool)
    seam[:, N // 2 - 2:N // 2 + 2] = True
    seam[N // 2 - 2:N // 2 + 2, :] = True
    for name in a:
        x, y = a[name].astype(np.float64), b[name].astype(np.float64)
        np.testing.assert_array_equal(np.isfinite(x), np.isfinite(y), err_msg=name)
        ok = np.isfinite(x)
        if name.startswith("radiance."):
            rel = np.abs(x - y)[ok & seam] / np.abs(x)[ok & seam]
            assert rel.max() <= 1e-4, (name, rel.max())            # worst pixel along the seams
        np.testing.assert_allclose(y[ok], x[ok], rtol=1e-4, atol=1e-6, err_msg=name)
    # cast shadows cross the vertical seam (one bump) and the horizontal one (the other): pixels at
    # under half their material's median radiance, on both sides of the seam
    r, code = a["radiance.red"], a["id.ssmc_code"]
    shadow = np.zeros_like(seam)
    for c in (4, 5):
        sel = code == c
        shadow |= sel & (r < 0.5 * np.median(r[sel]))
    h = N // 2
    assert shadow[:, h - 1].any() and shadow[:, h].any(), "no shadow across the vertical seam"
    assert shadow[h - 1, :].any() and shadow[h, :].any(), "no shadow across the horizontal seam"
    assert meta["tiled"]["plan"]["grid"] == [2, 2]


def test_killed_worker_every_tile_once_and_rerun_skips(runs):
    tiles = runs["tiled"] / "tiles"
    keys = sorted(p.name for p in tiles.iterdir() if p.is_dir() and p.name != "progress")
    assert len(keys) == 4 and all(k.startswith("ssmc-tile-") for k in keys)          # no duplicate, none missing
    assert all((tiles / k / "render.json").is_file() for k in keys)
    assert sorted(p.name for p in tiles.iterdir() if not p.is_dir()) == []    # no partial attempt
    prog = runs["first"]
    assert prog["total"] == 4 and prog["done"] == 4 and prog["eta_s"] == 0.0 and prog["skipped"] == 0
    assert prog["status"] == "done" and prog["earlier_runs"] == []
    # the killed worker's tile was rendered again by a live worker, and its lost attempt counted
    # (issue #30 item 5: failed_attempts was always 0)
    assert prog["tiles"][runs["killed_key"]]["worker_pid"] != runs["killed"]
    assert prog["tiles"][runs["killed_key"]]["attempts"] >= 2 and prog["failed_attempts"] >= 1
    assert prog["failed_attempts"] == sum(t["attempts"] - 1 - t["duplicate_successes"] for t in prog["tiles"].values())
    # exactly one successful attempt per tile is used: the one its folder names, one of this run's
    for k in keys:
        used = json.loads((tiles / k / "attempt.json").read_text())["attempt"]
        assert prog["tiles"][k]["attempt_used"] == used and used.startswith(k + ".")
    assert prog["duplicate_successes"] == sum(t["duplicate_successes"] for t in prog["tiles"].values())
    # the re-run added its own progress file and left the first run's as it was (item 5: it was
    # overwritten)
    runs_now = progress_runs(runs["tiled"])
    assert [n for n, _ in runs_now][0] == runs["first_name"] and len(runs_now) == 2
    assert (tiles / "progress" / runs["first_name"]).read_bytes() == runs["first_bytes"]
    second = runs_now[1][1]
    assert second["earlier_runs"] == [runs["first_name"]] and second["skipped"] == 4 and second["failed_attempts"] == 0
    assert runs_now[1][0].startswith("run-0002-") and runs["first_name"].startswith("run-0001-")
    assert "dashboard" in runs["stderr"] and "4/4 done" in runs["stderr"]
    assert "4 of 4 tiles done already" in runs["rerun"]
    assert not any(p.name.startswith(".ssmc") for p in runs["tiled"].iterdir())        # lock and run folder gone
    meta = json.loads((runs["tiled"] / "render.json").read_text())
    assert sorted(meta["tiled"]["progress"]["tiles"]) == keys


def test_mosaic_geotiff_is_tiled_compressed_georeferenced(runs):
    import tifffile

    from ssmc_addon.core.terrain.rasters import read_geotiff
    path = runs["tiled"] / "radiance.tif"
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        assert page.is_tiled and page.compression == tifffile.COMPRESSION.ADOBE_DEFLATE
        data = page.asarray()                     # (bands, rows, cols): one plane per band (core.files.cog)
    ch, _h, meta = read_exr(runs["tiled"] / "radiance.exr")
    for k, b in enumerate(meta["bands"]):
        np.testing.assert_array_equal(data[k], ch[f"radiance.{b['name']}"])
    _raw, g = read_geotiff(path)
    # the image's pixel grid: 80 px of 1 m centred on the DEM's valid box = the DEM's own samples
    assert g["crs"] == "EPSG:32616" and g["sx"] == g["sy"] == 1.0
    assert g["x0"] == pytest.approx(500000.5, abs=1e-6) and g["y0"] == pytest.approx(3999999.5, abs=1e-6)
    # issue #29: the mosaic is a COG GDAL reads with the DEM's CRS, the transform and the band
    # descriptions, and a STAC Item sits beside it
    import rasterio
    from rio_cogeo import cogeo
    import pystac
    assert cogeo.cog_validate(str(path), strict=True)[0]
    with rasterio.open(path) as f:
        assert f.crs.to_epsg() == 32616
        assert tuple(f.transform)[:6] == pytest.approx((1.0, 0.0, 500000.0, 0.0, -1.0, 4000000.0), abs=1e-9)
        for k, b in enumerate(meta["bands"]):
            assert f.descriptions[k].startswith(b["name"]) and f"{b['center_um']:g} um" in f.descriptions[k]
            np.testing.assert_array_equal(f.read(k + 1), ch[f"radiance.{b['name']}"])
    pystac.Item.from_file(str(runs["tiled"] / "render.stac.json")).validate()


def test_mosaic_over_the_memory_limit_is_a_streamed_geotiff(runs, tmp_path):
    """An image over the in-memory mosaic's pixels: the GeoTIFF written tile row by tile row from
    the same tiles equals the in-memory one (no overviews), published with render.json only."""
    import tifffile

    from ssmc_addon.core.scale import scaleout as S
    from ssmc_addon.core.files.atomic import output_run
    from ssmc_addon.core.render.scene import load_scene
    sc = load_scene(runs["dir"] / "scene.toml")
    plan = S.plan_tiles(sc, (2, 2))
    out = tmp_path / "big"
    with output_run(out, what="test") as run:
        paths = S.write_mosaic(run, out, plan, sc, runs["tiled"] / "tiles", {"total": 4}, max_pixels=100)
    assert sorted(p.name for p in out.iterdir()) == ["radiance.tif", "render.json", "render.stac.json"] == sorted(
        p.name for p in paths.values())
    with tifffile.TiffFile(out / "radiance.tif") as a, tifffile.TiffFile(runs["tiled"] / "radiance.tif") as b:
        assert a.pages[0].is_tiled and not a.pages[0].subifds and len(a.pages) == 1
        # streamed: samples contiguous (rows, cols, bands); the in-memory COG: one plane per band
        np.testing.assert_array_equal(np.moveaxis(a.pages[0].asarray(), -1, 0), b.pages[0].asarray())
        assert a.pages[0].tags["ModelTiepointTag"].value == b.pages[0].tags["ModelTiepointTag"].value
    import rasterio
    with rasterio.open(out / "radiance.tif") as a, rasterio.open(runs["tiled"] / "radiance.tif") as b:
        assert a.descriptions == b.descriptions and a.units == b.units      # band names, wavelengths, unit
        assert a.crs == b.crs and a.transform == b.transform
    assert "GeoTIFF only" in json.loads((out / "render.json").read_text())["tiled"]["mosaic"]

"""Off-nadir orthographic renders get their radiance GeoTIFF on the DEM's grid, orthorectified by the
seen surface points (issue #29 item 2: "every render whose view is orthographic"): each DEM cell
takes the pixel whose seen point is nearest its centre; cells no pixel sees are NaN. The expected
pixel per cell comes from a brute-force distance matrix here, the seen points from the analytic
intersection of an oblique parallel ray bundle with a tilted plane."""
from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio
from rio_cogeo import cogeo

from ssmc_addon.core.files import cog
from ssmc_addon.core.terrain.dem import read_dem

S = 30.0            # DEM spacing, m
NY, NX = 40, 56
A, B = 0.12, -0.05  # the plane z = A x + B y + 300 (local metres)


def _plane_dem(tmp_path):
    x_ul, y_ul = 500000.0, 4000000.0
    tr = rasterio.Affine(S, 0, x_ul, 0, -S, y_ul)
    cols, rows = np.meshgrid(np.arange(NX) + 0.5, np.arange(NY) + 0.5)
    # local metres: the grid's centre is (0, 0) (docs/terrain.md)
    xl, yl = (cols - NX / 2) * S, (NY / 2 - rows) * S
    p = tmp_path / "plane.tif"
    with rasterio.open(p, "w", driver="GTiff", width=NX, height=NY, count=1, dtype="float64",
                       crs="EPSG:32616", transform=tr) as d:
        d.write(A * xl + B * yl + 300.0, 1)
    return read_dem(p), p, tr


def _seen_points(zenith_deg, azimuth_deg, h, w, step):
    """(h, w, 3) points where a parallel bundle of rays along -to_view, through an image-plane lattice
    of `step` m about the origin, meets the plane z = A x + B y + 300."""
    z, a = math.radians(zenith_deg), math.radians(azimuth_deg)
    v = np.array([math.sin(z) * math.sin(a), math.sin(z) * math.cos(a), math.cos(z)])   # to the viewer
    right = np.cross([0.0, 0.0, 1.0], v)
    right /= np.linalg.norm(right)
    up = np.cross(v, right)
    r, c = np.meshgrid(np.arange(h) - (h - 1) / 2, np.arange(w) - (w - 1) / 2, indexing="ij")
    o = (c[..., None] * right - r[..., None] * up) * step + 1000.0 * v          # image-plane points
    # o - t v on the plane: o_z - t v_z = A (o_x - t v_x) + B (o_y - t v_y) + 300
    t = (o[..., 2] - A * o[..., 0] - B * o[..., 1] - 300.0) / (v[2] - A * v[0] - B * v[1])
    return o - t[..., None] * v


def _brute_force(dem, pts, valid):
    """Each cell's pixel by exhaustive distances (pixels in chunks): the pixel nearest the cell centre
    among the pixels whose nearest cell it is, within 0.75 of a cell; -1 where there is none."""
    x, y = (np.asarray(q).reshape(-1) for q in dem.xy())
    p = pts[..., :2].reshape(-1, 2)
    ok = valid.reshape(-1)
    nearest, dist = np.empty(len(p), int), np.empty(len(p))
    for s in range(0, len(p), 2048):
        d = np.hypot(p[s:s + 2048, None, 0] - x[None, :], p[s:s + 2048, None, 1] - y[None, :])
        nearest[s:s + 2048] = np.argmin(d, axis=1)
        dist[s:s + 2048] = d[np.arange(len(d)), nearest[s:s + 2048]]
    dist[~ok] = np.inf
    best = np.full(x.size, -1)
    for cell in range(x.size):
        mine = np.flatnonzero((nearest == cell) & (dist <= 0.75 * S))
        if mine.size:
            best[cell] = mine[np.argmin(dist[mine])]
    return best.reshape(NY, NX)


@pytest.mark.parametrize("zenith,azimuth", [(35.0, 120.0), (50.0, 300.0)])
def test_off_nadir_cells_take_the_pixel_seeing_nearest_their_centre(tmp_path, zenith, azimuth):
    dem, _p, tr = _plane_dem(tmp_path)
    h, w, step = 150, 150, 0.6 * S      # 2700 m square footprint: covers the 1680 x 1200 m grid rotated
    pts = _seen_points(zenith, azimuth, h, w, step)
    valid = np.ones((h, w), bool)
    cam = {"projection": "orthographic", "view_zenith_deg": zenith, "gsd_m": step,
           "target_m": [0.0, 0.0, 300.0], "resolution_px": [w, h]}
    g, why = cog.ortho_georef(dem, cam, position=pts, valid=valid)
    assert g.mode == "dem_grid" and g.shape == (NY, NX) and "orthorectified" in why
    assert tuple(g.transform) == pytest.approx((S, 0.0, tr.c, 0.0, -S, tr.f))
    best = _brute_force(dem, pts, valid)
    rows, cols, inside = g.index
    np.testing.assert_array_equal(inside, best >= 0)
    np.testing.assert_array_equal((rows * w + cols)[inside], best[inside])
    # the footprint covers the grid with pixels of 0.6 of a cell (on the image plane): every cell is seen
    assert inside.all(), f"{(~inside).sum()} cells unseen"
    # the radiance planes through the writer, read back by GDAL on the DEM's grid
    planes = np.stack([1.0 + 1e-3 * pts[..., 0] + 2e-3 * pts[..., 1],
                       5.0 - 1e-3 * pts[..., 0]]).astype(np.float32)
    bands = [{"name": "b1", "center_um": 0.55, "fwhm_um": 0.04}, {"name": "b2", "center_um": 0.86, "fwhm_um": 0.04}]
    out = tmp_path / "r.tif"
    cog.write_cog(out, g.sample(planes, np.nan), g, bands=bands, unit="W m^-2 sr^-1 um^-1", nodata="nan")
    assert cogeo.cog_validate(str(out), strict=True)[0]
    with rasterio.open(out) as f:
        assert f.crs == rasterio.crs.CRS.from_epsg(32616) and f.shape == (NY, NX)
        got = f.read()
    flat = planes.reshape(2, -1)
    np.testing.assert_array_equal(got.reshape(2, -1)[:, inside.reshape(-1)], flat[:, best[inside]])


def test_cells_no_pixel_sees_are_nan(tmp_path):
    """Pixels that see only the west half (the rest hidden, e.g. behind a ridge): the east cells, farther
    than 0.75 of a cell from every seen point, get no pixel."""
    dem, _p, _tr = _plane_dem(tmp_path)
    h, w = 150, 150
    pts = _seen_points(35.0, 120.0, h, w, 0.6 * S)
    valid = pts[..., 0] < 0.0
    g, why = cog.ortho_georef(dem, {"projection": "orthographic", "view_zenith_deg": 35.0, "gsd_m": 18.0,
                                    "target_m": [0, 0, 300], "resolution_px": [w, h]}, position=pts, valid=valid)
    rows, cols, inside = g.index
    x = np.asarray(dem.xy()[0])
    assert not inside[x > 0.75 * S].any()
    assert inside[x < -S].all()
    frac = float(inside.mean())
    assert f"{frac:.1%} of the cells seen" in why and 0.4 < frac < 0.6
    planes = np.ones((1, h, w), np.float32)
    assert np.isnan(g.sample(planes, np.nan)[0][~inside]).all()


def test_off_nadir_without_positions_gives_no_geotiff(tmp_path):
    dem, _p, _tr = _plane_dem(tmp_path)
    g, why = cog.ortho_georef(dem, {"projection": "orthographic", "view_zenith_deg": 20.0, "gsd_m": 10,
                                    "target_m": [0, 0, 0], "resolution_px": [8, 8]})
    assert g is None and "off-nadir" in why


def test_raster_method_render_cog_is_the_dem_grid(tmp_path):
    """A nadir render whose pixels are the DEM's posts runs by the raster method (no Blender); its
    radiance.tif is on the DEM's own grid (GDAL's transform of the DEM file), values = the EXR's."""
    import json
    import subprocess
    import sys

    from ssmc_addon.core.files.outputs import read_exr
    from ssmc_addon.core.files.paths import ROOT_DIR
    ny, nx = 32, 48
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    tr = rasterio.Affine(10.0, 0, 512340.0, 0, -10.0, 4050960.0)
    with rasterio.open(tmp_path / "dem.tif", "w", driver="GTiff", width=nx, height=ny, count=1,
                       dtype="float32", crs="EPSG:32616", transform=tr) as d:
        d.write((200.0 + 2.0 * xx + 20.0 * np.exp(-((xx - 24) ** 2 + (yy - 16) ** 2) / 60.0)).astype(np.float32), 1)
    (tmp_path / "s.toml").write_text('schema = 1\nname = "raster-cog"\n[terrain]\ndem = "dem.tif"\ndefault_code = 4\n'
                                     '[sun]\nazimuth_deg = 135.0\nelevation_deg = 40.0\n[sensor]\npreset = "rgb"\n'
                                     '[camera]\nprojection = "orthographic"\nview_zenith_deg = 0.0\n'
                                     f'resolution = [{nx}, {ny}]\ngsd_m = 10.0\n')
    code = ("import sys; from ssmc_addon.cli import main; rc = main(['render', sys.argv[1], '--out', sys.argv[2]]); "
            "assert 'bpy' not in sys.modules, 'bpy imported'; sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "s.toml"), str(tmp_path / "o")], capture_output=True,
                       text=True, cwd=str(tmp_path), timeout=300, env={**__import__("os").environ, "PYTHONPATH": str(ROOT_DIR)})
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "o" / "render.json").read_text())
    assert meta["render"]["method"] == "raster" and "geotiff" in meta["files"], meta.get("gis")
    ch, _h, _m = read_exr(tmp_path / "o" / "radiance.exr")
    assert cogeo.cog_validate(str(tmp_path / "o" / "radiance.tif"), strict=True)[0]
    with rasterio.open(tmp_path / "o" / "radiance.tif") as f:
        assert f.crs == rasterio.crs.CRS.from_epsg(32616)
        assert tuple(f.transform)[:6] == pytest.approx(tuple(tr)[:6], abs=1e-6)
        assert f.shape == (ny, nx)
        for k, b in enumerate(meta["bands"]):
            np.testing.assert_array_equal(f.read(k + 1), ch[f"radiance.{b['name']}"])

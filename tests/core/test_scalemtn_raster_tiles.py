"""Issue #30 "what must be shown", the raster method (core.render.raster, no Blender): a mountain
DEM (relief >= 1.5 km) rendered in 4 x 4 tiles, each tile one task on a local Dask cluster of 2
worker processes, one worker SIGKILLed while it holds a tile, equals the untiled render bit for bit,
noise off and noise on; the halo in posts.

Each task is what a tile of the raster method needs and nothing else: its DEM window (the posts
it renders plus `area.halo_posts` on each side, clipped at the area's edges), the whole area's
horizons computed once by the driver (core.render.raster.area_horizons: search distances and the
far-field pyramid, sent to the workers), core.render.raster.render_raster(area=, offset=) on the
window, and for the noise core.sensing.noise.apply on the rendered posts with the PSF's halo
(radius R = psf_radius_px) at their global pixel coordinates (origin=); the tile keeps its own
posts. (tests/core/test_tiles30_mountain.py renders 4 x 4 Dask blocks on one process's scheduler
and sends only the noise to the cluster; here the render itself runs on the cluster.)

The kill is deterministic, not timed: the first attempt of one tile renders its window, records
its worker's pid and then waits (up to 120 s) to be killed; the test SIGKILLs that worker; Dask
reschedules the task (retries) on a live worker, whose attempt runs through."""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics.geometry import sun_vector, view_vector
from ssmc_addon.core.physics.spectral import Band, BandSet
from ssmc_addon.core.render import raster
from ssmc_addon.core.sensing import noise

import cloudpickle  # noqa: E402  (a dependency of distributed)
import distributed  # pinned test dependency: missing fails, never skips

pytestmark = pytest.mark.slow

BANDS = BandSet([Band("blue", 0.47, 0.06), Band("green", 0.55, 0.06), Band("red", 0.65, 0.06)])
DIRECT = np.array([1500.0, 1800.0, 1600.0])        # W m^-2 um^-1
SKY = np.array([150.0, 120.0, 90.0])               # W m^-2 um^-1
N, SPACING, TILE = 192, 12.0, 48                   # 2.3 km at 12 m posts, 4 x 4 tiles of 48 posts
NEAR = 24                                          # near-field posts (288 m); beyond: the far field
NOISE = {"enabled": True, "seed": 11, "snr": 50.0, "read_noise_e": 3.0, "mtf_nyquist": 0.3}
LAYERS = ("geometry.sun_visibility", "geometry.sky_view", "position.X", "position.Y")

# the task functions below travel to the workers by value (this test module is not importable there)
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _mountain():
    """Two peaks and a ridge on 192 x 192 posts of 12 m: 1.57 km of relief (m)."""
    y, x = np.mgrid[0:N, 0:N].astype(float) * SPACING
    return (1350.0 * np.exp(-(((x - 800) / 420) ** 2 + ((y - 950) / 360) ** 2))
            + 900.0 * np.exp(-(((x - 1650) / 300) ** 2 + ((y - 650) / 450) ** 2))
            + 300.0 * np.exp(-(((x - y) / 130) ** 2)) + 200.0)


def render_tile(job: dict) -> dict:
    """One tile (module doc): the raster render of its window, the noise on its rendered posts,
    its own posts kept."""
    (a0, a1, b0, b1), (p0, p1, q0, q1), (r0, r1, c0, c1) = job["dem_window"], job["rendered"], job["tile"]
    z, codes, x, y = job["z"], job["codes"], job["x"], job["y"]
    res = raster.render_raster(z[a0:a1, b0:b1], codes[a0:a1, b0:b1], SPACING, job["params"], bands=BANDS,
                               direct=DIRECT, sky=SKY, to_sun=job["to_sun"], to_view=job["to_view"],
                               x_m=x[None, b0:b1], y_m=y[a0:a1, None], area=job["area"], offset=(a0, b0))
    hold = job.get("hold")
    if hold is not None:
        try:
            with open(hold, "x") as f:              # the first attempt only: wait to be killed
                f.write(str(os.getpid()))
            t0 = time.monotonic()
            while time.monotonic() - t0 < 120.0:
                time.sleep(0.1)
        except FileExistsError:
            pass
    rp = (slice(p0 - a0, p1 - a0), slice(q0 - b0, q1 - b0))          # the rendered posts in the window
    noisy = noise.apply(res.radiance[rp], job["noise"], origin=(p0, q0))
    own = (slice(r0 - p0, r1 - p0), slice(c0 - q0, c1 - q0))           # the tile's posts in the rendered ones
    out = {"radiance": res.radiance[rp][own], "noisy": noisy[own], "pid": os.getpid(),
           "halo_posts": res.info["halo_posts"]}
    out.update({k: res.layers[k][rp][own] for k in LAYERS})
    return out


def test_mountain_raster_4x4_tiles_on_a_cluster_one_worker_killed_noise_off_and_on(tmp_path):
    z = _mountain()
    relief = float(np.ptp(z))
    assert relief >= 1500.0
    lib = load_library()
    params = {c: lib.get(c).params(BANDS) for c in (4, 5)}
    codes = np.where(np.arange(N)[None, :] < N // 2, 4, 5).repeat(N, axis=0)
    x = (np.arange(N) - 0.5 * (N - 1)) * SPACING
    y = (0.5 * (N - 1) - np.arange(N)) * SPACING
    to_sun, to_view = sun_vector(120.0, 25.0), view_vector(0.0, 0.0)
    area = raster.area_horizons(z, SPACING, to_sun=to_sun, to_view=to_view, near_posts=NEAR)
    # the halo in posts: the near field + 2 (26 posts = 312 m), not the shadow and sky searches
    # (relief / tan 25 deg = 3.37 km and ~10 x relief = 15.7 km, both capped near the grid's
    # diagonal: 3.24 km each, 270 posts)
    H = area.halo_posts
    assert H == NEAR + 2 and {"sun", "sky"} <= set(area.far)
    assert area.shadow_m > 10 * H * SPACING and area.sky_m > 8 * H * SPACING
    whole = raster.render_raster(z, codes, SPACING, params, bands=BANDS, direct=DIRECT, sky=SKY, to_sun=to_sun,
                                 to_view=to_view, x_m=x[None, :], y_m=y[:, None], area=area)
    assert (whole.layers["geometry.sun_visibility"] < 0.5).mean() > 0.01      # cast shadows cross the tiles
    m = noise.model_for(NOISE, BANDS, DIRECT)
    R = noise.psf_radius_px(m["psf_sigma_px"])
    ref_noisy = noise.apply(whole.radiance, m)
    assert np.mean(ref_noisy != whole.radiance) > 0.99

    def clip(lo, hi):
        return max(0, lo), min(N, hi)
    jobs = []
    for r0 in range(0, N, TILE):
        for c0 in range(0, N, TILE):
            p0, p1 = clip(r0 - R, r0 + TILE + R)
            q0, q1 = clip(c0 - R, c0 + TILE + R)
            a0, a1 = clip(p0 - H, p1 + H)
            b0, b1 = clip(q0 - H, q1 + H)
            jobs.append({"tile": (r0, r0 + TILE, c0, c0 + TILE), "rendered": (p0, p1, q0, q1),
                         "dem_window": (a0, a1, b0, b1)})
    assert len(jobs) == 16
    victim = 5                                       # an inner tile: halo on every side
    hold = tmp_path / "held-by"
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=40)
    try:
        with distributed.Client(cluster) as client:
            shared = client.scatter({"z": z, "codes": codes, "x": x, "y": y, "params": params, "area": area,
                                     "noise": m, "to_sun": to_sun, "to_view": to_view}, broadcast=True)
            futs = []
            for k, j in enumerate(jobs):
                job = dict(j, hold=str(hold) if k == victim else None)
                futs.append(client.submit(_with_shared, job, shared, key=f"raster-tile-{k}", retries=3, pure=False))
            t0 = time.monotonic()
            while not hold.exists() or not hold.read_text():
                assert time.monotonic() - t0 < 300, "the held tile never started"
                assert not futs[victim].done(), futs[victim]
                time.sleep(0.05)
            killed = int(hold.read_text())
            os.kill(killed, signal.SIGKILL)
            out = client.gather(futs)
    finally:
        cluster.close()
    assert out[victim]["pid"] != killed                 # rendered again by a live worker
    assert {o["halo_posts"] for o in out} == {H}
    mosaic = {k: np.empty_like(whole.layers[k]) for k in LAYERS}
    rad, noisy = np.empty_like(whole.radiance), np.empty_like(ref_noisy)
    for j, o in zip(jobs, out):
        r0, r1, c0, c1 = j["tile"]
        rad[r0:r1, c0:c1], noisy[r0:r1, c0:c1] = o["radiance"], o["noisy"]
        for k in LAYERS:
            mosaic[k][r0:r1, c0:c1] = o[k]
    np.testing.assert_array_equal(rad, whole.radiance)                  # noise off: bit for bit
    for k in LAYERS:
        np.testing.assert_array_equal(mosaic[k], whole.layers[k], err_msg=k)
    np.testing.assert_array_equal(noisy, ref_noisy)                     # noise on: bit for bit


def _with_shared(job, shared):
    return render_tile(dict(job, **shared))


def test_a_window_with_its_own_horizons_differs_so_the_area_horizons_are_what_make_tiles_equal():
    """The control: the same tile rendered with the window's own relief and far field (no `area`)
    is not the whole render's (so the equality above is not trivially true)."""
    z = _mountain()
    lib = load_library()
    params = {4: lib.get(4).params(BANDS)}
    codes = np.full(z.shape, 4)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(120.0, 25.0), to_view=view_vector(0.0, 0.0))
    area = raster.area_horizons(z, SPACING, to_sun=kw["to_sun"], to_view=kw["to_view"], near_posts=NEAR)
    H = area.halo_posts
    whole = raster.render_raster(z, codes, SPACING, params, area=area, **kw)
    r0, c0 = 48, 48
    a0, b0 = r0 - H, c0 - H
    win = (slice(a0, r0 + TILE + H), slice(b0, c0 + TILE + H))
    own = raster.render_raster(z[win], codes[win], SPACING, params, near_posts=NEAR, **kw)
    inner = (slice(H, H + TILE), slice(H, H + TILE))
    assert not np.array_equal(own.radiance[inner], whole.radiance[r0:r0 + TILE, c0:c0 + TILE])
    with_area = raster.render_raster(z[win], codes[win], SPACING, params, area=area, offset=(a0, b0), **kw)
    np.testing.assert_array_equal(with_area.radiance[inner], whole.radiance[r0:r0 + TILE, c0:c0 + TILE])

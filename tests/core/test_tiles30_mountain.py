"""Issue #30 "what must be shown", as far as this branch goes: a mountain DEM (relief >= 1.5 km),
rendered by the raster method (core.render.raster, issue #30 items 1-2, no Blender) whole and in 4 x 4
Dask blocks, and its sensor noise (PSF, shot and read noise) applied untiled and per block with the
PSF's halo on a local Dask cluster whose one worker is killed while blocks are in flight: every
radiance bit-equal to the untiled image, noise on and off; the halo in posts.

The raster render's Dask path runs on its own scheduler (core.render.raster.render_raster takes no
distributed client); the blocks of the noise are tasks of a LocalCluster of 2 worker processes
(core.sensing.noise.apply on each block's window with origin = its global pixel coordinates)."""
from __future__ import annotations

import os
import signal
import time

import numpy as np

from ssmc_addon.core.sensing import noise
from ssmc_addon.core.render import raster
from ssmc_addon.core.physics.geometry import sun_vector, view_vector
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics.spectral import Band, BandSet

import distributed  # pinned test dependency: missing fails, never skips
import pytest

pytestmark = pytest.mark.slow

BANDS = BandSet([Band("blue", 0.47, 0.06), Band("green", 0.55, 0.06), Band("red", 0.65, 0.06)])
DIRECT = np.array([1500.0, 1800.0, 1600.0])        # W m^-2 um^-1
SKY = np.array([150.0, 120.0, 90.0])
N, SPACING, BLOCK = 256, 10.0, 64                  # 2.56 km at 10 m posts, 4 x 4 blocks
NEAR = 32                                          # near-field posts (320 m); beyond: the far field


def _mountain():
    """Two peaks and a ridge, 1.62 km of relief, on 256 x 256 posts of 10 m (m)."""
    y, x = np.mgrid[0:N, 0:N].astype(float) * SPACING
    z = (1400.0 * np.exp(-(((x - 900) / 450) ** 2 + ((y - 1100) / 380) ** 2))
         + 900.0 * np.exp(-(((x - 1800) / 300) ** 2 + ((y - 700) / 500) ** 2))
         + 300.0 * np.exp(-(((x - y) / 120) ** 2)) + 200.0)
    return z


def test_mountain_raster_4x4_blocks_and_noise_on_a_cluster_with_a_worker_killed(tmp_path):
    z = _mountain()
    assert z.max() - z.min() >= 1500.0
    lib = load_library()
    params = {c: lib.get(c).params(BANDS) for c in (4, 5)}
    codes = np.where(np.arange(N)[None, :] < N // 2, 4, 5).repeat(N, axis=0)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(120.0, 25.0), to_view=view_vector(0.0, 0.0),
              near_posts=NEAR)
    whole = raster.render_raster(z, codes, SPACING, params, **kw)
    blocks = raster.render_raster(z, codes, SPACING, params, chunks=BLOCK, **kw)
    assert blocks.info["blocks"] == 16 and blocks.info["arrays"] == "dask"
    # the halo in posts: the near field + 2 (34), not the ~10 x relief (16 km) of the sky search;
    # beyond it the horizons come from the far-field pyramid computed once for the whole grid
    assert blocks.info["halo_posts"] == NEAR + 2 and set(blocks.info["far_field"]) >= {"sun", "sky"}
    np.testing.assert_array_equal(blocks.radiance, whole.radiance)          # noise off
    assert (whole.layers["geometry.sun_visibility"] < 0.5).mean() > 0.01    # cast shadows cross blocks

    m = noise.model_for({"enabled": True, "seed": 9, "snr": 50.0, "read_noise_e": 3.0, "mtf_nyquist": 0.3},
                        BANDS, DIRECT)
    ref = noise.apply(whole.radiance, m)
    R = noise.psf_radius_px(m["psf_sigma_px"])
    windows = []
    for r0 in range(0, N, BLOCK):
        for c0 in range(0, N, BLOCK):
            a0, a1, b0, b1 = max(0, r0 - R), min(N, r0 + BLOCK + R), max(0, c0 - R), min(N, c0 + BLOCK + R)
            windows.append(((r0, c0), (a0, a1, b0, b1)))
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=40)
    killed = None
    try:
        with distributed.Client(cluster) as client:
            pids = client.run(os.getpid)                  # {worker address: its process id}
            # 60 bands (the 3 x 20): blocks that run long enough (~1 s) to be caught in flight
            big = np.tile(whole.radiance, (1, 1, 20))
            mb = dict(m, applied=[True] * 60, electrons_per_radiance=m["electrons_per_radiance"] * 20)
            futs = [client.submit(noise.apply, big[a0:a1, b0:b1], mb, origin=(a0, b0), key=f"block-{k}",
                                  retries=3, pure=False) for k, (_o, (a0, a1, b0, b1)) in enumerate(windows)]
            t0 = time.monotonic()
            while killed is None and time.monotonic() - t0 < 120 and not all(f.done() for f in futs):
                busy = {w: keys for w, keys in client.processing().items() if keys}
                if busy:
                    addr = sorted(busy)[0]
                    killed = pids[addr]
                    unfinished = sum(not f.done() for f in futs)
                    os.kill(killed, signal.SIGKILL)
                time.sleep(0.05)
            out = client.gather(futs)
    finally:
        cluster.close()
    assert killed is not None and unfinished > 0, "no worker was killed while blocks were in flight"
    mosaic = np.empty(big.shape)
    for ((r0, c0), (a0, _a1, b0, _b1)), blk in zip(windows, out):
        mosaic[r0:r0 + BLOCK, c0:c0 + BLOCK] = blk[r0 - a0:r0 - a0 + BLOCK, c0 - b0:c0 - b0 + BLOCK]
    np.testing.assert_array_equal(mosaic, noise.apply(big, mb))          # noise on: bit for bit
    np.testing.assert_array_equal(mosaic[..., :3], ref)                  # the first 3 bands: the 3-band draws

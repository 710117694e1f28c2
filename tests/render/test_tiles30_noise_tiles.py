"""Issue #30 item 4: a tiled render with [sensor.noise] on (PSF, shot and read noise) equals the
untiled render bit for bit, one Dask worker killed mid-tile: every draw is keyed by the pixel's
global coordinates (core.sensing.noise.pixel_words) and each tile renders the PSF's halo (16 px here) and
keeps its own pixels (core.scale.scaleout.psf_halo_px). Before, the refusal read "sensor noise cannot be
rendered with --tiles yet" (and the mosaic had differed in 98 % of pixels). Both renders by the
Cycles deferred method (method "auto" would render the untiled image by the raster method)."""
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

pytestmark = pytest.mark.slow
NOISE = ('method = "deferred"\n'
         "[sensor.noise]\nenabled = true\nseed = 5\nsnr = 40.0\nread_noise_e = 3.0\nmtf_nyquist = 0.3\n")


def _cmd(scene, out, *extra):
    return [sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out), *extra]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT_DIR))


def test_tiled_equals_untiled_with_noise_on_and_a_worker_killed(tmp_path):
    scene = make_scene(tmp_path, extra=NOISE)
    full = subprocess.run(_cmd(scene, tmp_path / "full"), capture_output=True, text=True, env=_env(), timeout=300)
    assert full.returncode == 0, full.stderr
    out = tmp_path / "tiled"
    job, killed, _key = run_killing_one_worker(_cmd(scene, out, "--tiles", "2x2", "--local-workers", "2"),
                                               out, _env())
    assert job.returncode == 0, job.stderr
    assert killed is not None, "no tile process was seen to kill"
    a, _h, meta_a = read_exr(tmp_path / "full" / "radiance.exr")
    b, _h, meta_b = read_exr(out / "radiance.exr")
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(b[name], a[name], err_msg=name)
    assert meta_a["noise"]["enabled"] and meta_b["noise"] == meta_a["noise"]
    plan = meta_b["tiled"]["plan"]
    assert plan["psf_halo_px"] == 16 and plan["grid"] == [2, 2]
    assert sorted(t["rendered_px"] for t in plan["tiles"]) == [[0, 0, 56, 56], [0, 24, 56, 56], [24, 0, 56, 56],
                                                              [24, 24, 56, 56]]
    [(_n, prog)] = progress_runs(out)
    assert prog["failed_attempts"] >= 1 and prog["done"] == 4
    # the noise is there: the noise-free radiance of a flat patch is smooth, the noisy one is not
    r = a["radiance.red"].astype(np.float64)
    assert np.nanstd(np.diff(r[70:78, 2:20], axis=1)) > 0.01 * np.nanmean(r[70:78, 2:20])
    assert json.loads((out / "render.json").read_text())["noise"]["psf_sigma_px"] > 0

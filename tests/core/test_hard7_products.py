"""Hardening round 7, item 1: an untiled `render` whose [output] products can write no image
(products = ["cog"] on a DEM whose CRS has no EPSG code, ["envi"] with fewer bands than an ENVI cube
needs) rendered the whole scene and only then failed. Now the products' preconditions are checked
before the first render by the tiled mosaic's one rule (core.files.outputs.products_rule, through
core.render.renderrun.check_products): exit 2 naming the DEM and its crs (or [output] products),
nothing rendered (the raster renderer is replaced by one that fails if called), nothing written.
The raster method renders without Blender, so these run in the core tier; the Cycles path:
tests/blender/test_hard7_operators.py."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.errors import SSMCInputError
from tests.gis30_crs import custom_crs_scene
from tests.scaleout_scene import make_scene


class Rendered(AssertionError):
    pass


@pytest.fixture
def no_render(monkeypatch):
    """core.render.raster.render_raster replaced by one that fails the test if anything renders."""
    from ssmc_addon.core.render import raster

    def _must_not_render(*a, **k):
        raise Rendered("the raster renderer was called before [output] products were checked")
    monkeypatch.setattr(raster, "render_raster", _must_not_render)


def _render_file(scene, out):
    from ssmc_addon.cli.cmd_render import render_file
    return render_file(scene, out)


def test_cog_only_on_a_crs_without_epsg_refused_before_rendering(tmp_path, no_render):
    scene = custom_crs_scene(tmp_path / "s", extra='method = "raster"\n[output]\nproducts = ["cog"]\n', n=16)
    out = tmp_path / "out"
    with pytest.raises(SSMCInputError) as ei:
        _render_file(scene, out)
    e = ei.value
    assert str(e.file) == str(tmp_path / "s" / "dem.tif") and e.field == "crs" and e.entry == "[terrain] dem"
    assert "EPSG" in e.message and "custom TM 87.3W" in e.message and "products" in e.message, e.message
    assert not out.exists()
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["classes.tif", "dem.tif", "scene.toml"]


def test_envi_only_with_three_bands_refused_before_rendering(tmp_path, no_render):
    """An ENVI cube needs core.files.cog.ENVI_MIN_BANDS (11) bands; the rgb preset has 3."""
    scene = make_scene(tmp_path / "s", n=16, extra='method = "raster"\n[output]\nproducts = ["envi"]\n')
    out = tmp_path / "out"
    with pytest.raises(SSMCInputError) as ei:
        _render_file(scene, out)
    e = ei.value
    assert str(e.file) == str(scene) and e.entry == "[output]" and e.field == "products"
    assert "at least 11 bands (3 here)" in e.message, e.message
    assert not out.exists()


def test_cog_only_with_an_epsg_dem_still_renders_the_cog(tmp_path):
    """The check refuses only a set that can write no image: the same scene on an EPSG:32616 DEM
    writes its COG (and STAC Item, render.json), no EXR, no preview."""
    scene = make_scene(tmp_path / "s", n=16, extra='method = "raster"\n[output]\nproducts = ["cog"]\n')
    out = tmp_path / "out"
    _render_file(scene, out)
    assert sorted(p.name for p in out.iterdir()) == ["radiance.tif", "render.json", "render.stac.json"]


def test_exr_and_cog_on_a_crs_without_epsg_writes_the_exr(tmp_path):
    scene = custom_crs_scene(tmp_path / "s", extra='method = "raster"\n[output]\nproducts = ["exr", "cog"]\n', n=16)
    out = tmp_path / "out"
    _render_file(scene, out)
    assert sorted(p.name for p in out.iterdir()) == ["radiance.exr", "render.json", "render.stac.json"]


def test_command_line_exit_2_one_line_and_no_render(tmp_path):
    scene = custom_crs_scene(tmp_path / "s", extra='method = "raster"\n[output]\nproducts = ["cog"]\n', n=16)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=300)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(tmp_path / "s" / "dem.tif") in lines[0] and "field 'crs'" in lines[0], lines[0]
    assert "ssmc render:" not in r.stderr                  # no render started (its progress lines)
    assert not out.exists()

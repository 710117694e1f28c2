"""Issue #30 (the raster pipeline's throughput): only the outputs the user asks for are written
([output] products), the preview's colour-science import is paid only with a preview, and the
raster render's heap reuse (core.render.raster.heap_reuse) changes no pixel.

Expected values are independent of the code under test: the COG of a render that writes only the
COG is compared with the COG of the default render (all products, the code path of before the
key); the file lists are the ones the key names."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.render.scene import validate_scene
from ssmc_addon.errors import SSMCInputError
from tests.scaleout_scene import make_scene

ROOT = Path(__file__).resolve().parents[2]

#: renders the scene in this process and reports whether colour-science was imported
RUN = r"""
import json, sys
from ssmc_addon.cli.cmd_render import render_file
paths = render_file(sys.argv[1], sys.argv[2], None)
print(json.dumps({"colour": "colour" in sys.modules, "matplotlib": "matplotlib" in sys.modules,
                  "dask": "dask" in sys.modules, "openexr": "OpenEXR" in sys.modules, "paths": sorted(paths)}))
"""


def _render(scene, out):
    p = subprocess.run([sys.executable, "-c", RUN, str(scene), str(out)], cwd=ROOT, capture_output=True,
                       text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"})
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _cog(path):
    import tifffile
    with tifffile.TiffFile(path) as t:
        return t.pages[0].asarray()


def test_products_cog_only_writes_the_cog_and_skips_colour(tmp_path):
    full = make_scene(tmp_path / "full", n=48, extra='method = "auto"\n')
    only = make_scene(tmp_path / "only", n=48, extra='method = "auto"\n[output]\nproducts = ["cog"]\n')
    a = _render(full, tmp_path / "o_full")
    b = _render(only, tmp_path / "o_only")
    assert a["colour"]                        # the default writes the preview (colour-science)
    assert not b["colour"] and not b["matplotlib"]
    # nor dask (a grid of one block: the numpy path) nor OpenEXR (no EXR); render.json's versions
    # come from the distributions' metadata
    assert a["openexr"] and not b["openexr"] and not b["dask"]
    assert sorted(p.name for p in (tmp_path / "o_full").iterdir()) == [
        "preview.png", "radiance.exr", "radiance.tif", "render.json", "render.stac.json"]
    assert sorted(p.name for p in (tmp_path / "o_only").iterdir()) == [
        "radiance.tif", "render.json", "render.stac.json"]
    assert b["paths"] == ["geotiff", "json", "stac"]
    meta = json.loads((tmp_path / "o_only" / "render.json").read_text())
    assert meta["products"] == ["cog"]
    assert meta["files"] == {"geotiff": "radiance.tif", "json": "render.json", "stac": "render.stac.json"}
    assert "channels" not in meta and "exr" not in meta           # no EXR: no EXR channel table
    assert "not written" in meta["preview"]["method"]
    assert meta["render"]["method"] == "raster"
    from importlib.metadata import version
    assert meta["versions"]["dask"] == version("dask") and meta["versions"]["openexr"] == version("OpenEXR")
    stac = json.loads((tmp_path / "o_only" / "render.stac.json").read_text())
    assert sorted(stac["assets"]) == ["geotiff", "json"]
    meta_full = json.loads((tmp_path / "o_full" / "render.json").read_text())
    assert meta_full["products"] == ["exr", "preview", "cog", "envi"]
    assert meta["scene"]["hash"] == meta_full["scene"]["hash"]    # which files, not which pixels
    ca, cb = _cog(tmp_path / "o_full" / "radiance.tif"), _cog(tmp_path / "o_only" / "radiance.tif")
    assert ca.shape == cb.shape and ca.dtype == np.float32
    assert np.array_equal(ca, cb, equal_nan=True)                 # the same pixels, bit for bit


def test_products_exr_without_preview(tmp_path):
    sc = make_scene(tmp_path / "s", n=32, extra='method = "auto"\n[output]\nproducts = ["exr", "cog"]\n')
    r = _render(sc, tmp_path / "o")
    assert not r["colour"]
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "radiance.exr", "radiance.tif", "render.json", "render.stac.json"]
    meta = json.loads((tmp_path / "o" / "render.json").read_text())
    assert any(c["name"] == "geometry.incidence_deg" for c in meta["channels"])


@pytest.mark.parametrize("value, words", [([], "non-empty"), (["exr", "exr"], "twice"),
                                          (["preview"], "no image"), (["png"], "unknown product"),
                                          ("cog", "expected list")])
def test_products_refused(value, words):
    raw = {"terrain": {"default_code": 1}, "sun": {"azimuth_deg": 100.0, "elevation_deg": 30.0},
           "output": {"products": value}}
    with pytest.raises(SSMCInputError) as ei:
        validate_scene(raw)
    assert ei.value.field == "products" and "[output]" in str(ei.value) and words in str(ei.value)


def test_products_no_image_for_this_render_refused_before_publishing(tmp_path):
    """products without exr on a render with no COG (no georeference: the flat calibration plane)
    is refused with exit 2 and nothing published."""
    scene = tmp_path / "flat.toml"
    scene.write_text('schema = 1\n[terrain]\ndefault_code = 1\n[sun]\nazimuth_deg = 100.0\nelevation_deg = 30.0\n'
                     '[camera]\nresolution = [8, 8]\n[output]\nproducts = ["cog"]\n', encoding="utf-8")
    from ssmc_addon.core.files.outputs import write_outputs
    from ssmc_addon.core.files.atomic import output_run
    out = tmp_path / "o"
    meta = {"bands": [{"name": "b"}], "scene": {"name": "x", "hash": "0" * 64}, "versions": {"ssmc_addon": "0"}}
    with pytest.raises(SSMCInputError) as ei:
        with output_run(out) as run:
            write_outputs(out, {"exr": "radiance.exr", "json": "render.json", "preview": "preview.png"},
                          radiance=np.ones((4, 4, 1)), band_names=["b"], layers={}, metadata=meta,
                          preview_rgb8=None, run=run, gis={"georef": None, "reason": "no DEM"},
                          products=["cog"])
    assert ei.value.field == "products" and "no image" in str(ei.value)
    assert not (out / "render.json").exists() and not list(out.glob("*.tif"))


def test_heap_reuse_keeps_freed_arrays_and_changes_no_pixel():
    """Inside heap_reuse a freed 64 MiB array's pages are reused by the next one (no new page
    faults); outside, each is a fresh mmap (faults); the raster render is the same inside and out."""
    import resource

    from ssmc_addon.core.render import raster
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc mallopt: Linux only")

    def faults_of_second_array():
        a = np.ones(8 << 20)
        del a
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        b = np.ones(8 << 20)
        f1 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        del b
        return f1 - f0
    outside = faults_of_second_array()
    with raster.heap_reuse() as how:
        inside = faults_of_second_array()
    assert "glibc" in how
    assert outside > 0 and inside == 0, (outside, inside)
    assert faults_of_second_array() > 0          # the defaults are back after the block
    # the same pixels either way
    from ssmc_addon.core.physics.geometry import sun_vector, view_vector
    from tests.core.test_raster_render import BANDS, DIRECT, SKY, _hill, _params
    z, dx = _hill(n=64, height=300.0)
    codes = np.full(z.shape, 4)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(120.0, 20.0), to_view=view_vector(0.0, 0.0),
              near_posts=12, factor=4)
    r0 = raster.render_raster(z, codes, dx, _params(4), **kw)
    with raster.heap_reuse():
        r1 = raster.render_raster(z, codes, dx, _params(4), **kw)
    assert np.array_equal(r0.radiance, r1.radiance, equal_nan=True)
    assert np.array_equal(r0.layers["geometry.sky_view"], r1.layers["geometry.sky_view"], equal_nan=True)


def test_a_tile_always_writes_its_exr(tmp_path):
    """A tile of a tiled render (finish(gis=False): the mosaic makes the GIS files) writes its EXR
    even when [output] products leaves it out: the mosaic reads the tiles' EXRs."""
    from ssmc_addon.core.render.renderplan import prepare
    from ssmc_addon.core.render.renderrun import raster_choice, render_raster_scene
    from ssmc_addon.core.render.scene import load_scene
    sc = load_scene(make_scene(tmp_path / "s", n=24, extra='method = "auto"\n[output]\nproducts = ["cog"]\n'))
    prep = prepare(sc)
    ok, why = raster_choice(prep)
    assert ok
    import io
    paths = render_raster_scene(prep, tmp_path / "o", why, stream=io.StringIO(), gis=False)
    assert sorted(paths) == ["exr", "json"]
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["radiance.exr", "render.json"]
    meta = json.loads((tmp_path / "o" / "render.json").read_text())
    assert meta["products"] == ["exr", "cog"] and "channels" in meta

"""The install test (issue #2): build the linux-x64 zip for the running Blender series with
`./ssmc build`'s code, install it into a throwaway BLENDER_USER_RESOURCES with
`bpy.ops.extensions.package_install_files(..., enable_on_install=True)` in a subprocess, check that
its operators are registered and run, that the bundled wheels import on their own (not from this
venv) against Blender's numpy, then disable and uninstall cleanly (no files left, wheels removed)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow

INSTALL = textwrap.dedent(r'''
    import json, os, sys, bpy
    zip_path, report_path = sys.argv[1], sys.argv[2]
    rep = {}
    repos = [r.module for r in bpy.context.preferences.extensions.repos]
    rep["install"] = list(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))
    rep["enabled"] = "bl_ext.user_default.ssmc_terrain" in bpy.context.preferences.addons
    rep["operator"] = hasattr(bpy.types, "SSMC_OT_about")
    layer = sys.modules["bl_ext.user_default.ssmc_terrain.ssmc_addon.blender"]  # the installed copy
    classes = [c for m in layer._modules() for c in getattr(m, "CLASSES", ())]
    rep["classes"] = [c.__name__ for c in classes]
    rep["missing_classes"] = [c.__name__ for c in classes if not c.is_registered]
    rep["about"] = list(bpy.ops.ssmc.about())
    rep["about_json"] = json.loads(bpy.context.window_manager["ssmc_about"])
    rep["site"] = [p for p in sys.path if os.path.join("extensions", ".local") in p]
    rep["site_listing"] = sorted(os.listdir(rep["site"][0])) if rep["site"] else []
    json.dump(rep, open(report_path, "w"))
    # The bundled wheels on their own: a fresh Python that sees only them plus Blender's numpy.
    numpy_dir = os.path.dirname(os.path.dirname(__import__("numpy").__file__))
    only = os.path.join(os.path.dirname(report_path), "numpy_only")
    os.makedirs(only, exist_ok=True)
    for name in os.listdir(numpy_dir):
        if name == "numpy" or name.startswith("numpy.libs") or name.startswith("numpy-"):
            os.symlink(os.path.join(numpy_dir, name), os.path.join(only, name))
    certifi_dir = os.path.dirname(os.path.dirname(__import__("certifi").__file__))  # Blender ships it
    for name in os.listdir(certifi_dir):
        if name == "certifi" or name.startswith("certifi-"):
            os.symlink(os.path.join(certifi_dir, name), os.path.join(only, name))
    check = ("import sys; sys.path[:] = [p for p in sys.path if 'site-packages' not in p] + sys.argv[1:]\n"
             "import json, os, io, numpy, scipy.special, colour, OpenEXR, tifffile, imagecodecs, matplotlib, pyproj\n"
             "x, y = pyproj.Transformer.from_crs('EPSG:4326', 'EPSG:32616', always_xy=True).transform(-87.0, 36.0)\n"
             "e2 = (1 / 298.257223563) * (2 - 1 / 298.257223563); phi = numpy.linspace(0, numpy.radians(36.0), 200001)\n"
             "m = 6378137.0 * (1 - e2) / (1 - e2 * numpy.sin(phi) ** 2) ** 1.5; arc = float(((m[1:] + m[:-1]) / 2 * numpy.diff(phi)).sum())  # meridian arc, m\n"
             "assert abs(x - 500000.0) < 1e-6 and abs(y - 0.9996 * arc) < 1e-3, (x, y, arc)  # proj.db from the wheel\n"
             "t = pyproj.Transformer.from_crs('EPSG:4267', 'EPSG:4326', always_xy=True)  # NAD27 datum shift\n"
             "assert t.transform(-87.0, 36.0) != (-87.0, 36.0)\n"
             "matplotlib.use('Agg'); import matplotlib.pyplot as plt\n"
             "fig = plt.figure(); plt.plot([0, 1]); fig.savefig(os.devnull, format='png')\n"
             "a = numpy.arange(64 * 48, dtype=numpy.float32).reshape(64, 48)\n"
             "for kw in ({'compression': 'zlib', 'predictor': 3, 'tile': (32, 32)}, {'compression': 'lzw', 'predictor': 2}):\n"
             "    b = io.BytesIO(); tifffile.imwrite(b, a if 'tile' in kw else a.astype(numpy.int16), **kw)\n"
             "    assert (tifffile.imread(io.BytesIO(b.getvalue())) == (a if 'tile' in kw else a.astype(numpy.int16))).all()\n"
             "print(json.dumps({m.__name__: m.__file__ for m in (numpy, scipy, colour, OpenEXR, tifffile, imagecodecs, matplotlib, pyproj)}))")
    res = __import__("subprocess").run([sys.executable, "-I", "-B", "-c", check, rep["site"][0], only],
                                       capture_output=True, text=True)
    rep["wheels_rc"], rep["wheels_out"], rep["wheels_err"] = res.returncode, res.stdout, res.stderr[-3000:]
    rep["disable"] = list(bpy.ops.preferences.addon_disable(module="bl_ext.user_default.ssmc_terrain"))
    rep["operator_after_disable"] = hasattr(bpy.types, "SSMC_OT_about")
    rep["left_classes"] = [c.__name__ for c in classes if c.is_registered]
    rep["uninstall"] = list(bpy.ops.extensions.package_uninstall(
        repo_index=repos.index("user_default"), pkg_id="ssmc_terrain"))
    rep["site_listing_after"] = sorted(os.path.relpath(os.path.join(d, f), rep["site"][0]) for d, _, fs in os.walk(rep["site"][0]) for f in fs) if rep["site"] and os.path.isdir(rep["site"][0]) else []
    json.dump(rep, open(report_path, "w"))
''')


def test_build_install_enable_disable_uninstall(tmp_path):
    series = "current" if sys.version_info[:2] >= (3, 13) else "lts"
    dist = tmp_path / "dist"
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--series", series,
                          "--platform", "linux-x64", "--validate", "--out", str(dist)],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    zips = sorted(dist.glob("ssmc_terrain-*-linux_x64.zip"))
    assert len(zips) == 1, zips

    user = tmp_path / "user"
    user.mkdir()
    script = tmp_path / "install.py"
    script.write_text(INSTALL)
    report = tmp_path / "report.json"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user), PYTHONNOUSERSITE="1")
    res = subprocess.run([sys.executable, str(script), str(zips[0]), str(report)], capture_output=True,
                         text=True, env=env, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(report.read_text())
    assert rep["install"] == ["FINISHED"] and rep["enabled"] and rep["operator"]
    # every class of every MODULES entry is registered, as many as the checkout's own MODULES declare
    from ssmc_addon import blender as layer
    assert rep["classes"] == [c.__name__ for m in layer._modules() for c in getattr(m, "CLASSES", ())]
    assert rep["missing_classes"] == [], rep["missing_classes"]
    assert rep["about"] == ["FINISHED"], rep
    assert all(rep["about_json"]["dependencies"][d] for d in ("scipy", "colour-science", "OpenEXR",
                                                               "tifffile", "imagecodecs", "matplotlib",
                                                               "pyproj", "PROJ"))
    listing = {n.lower() for n in rep["site_listing"]}
    assert {"scipy", "colour", "matplotlib", "tifffile", "pyproj"} <= listing, listing
    assert "numpy" not in listing  # never bundled: Blender's own numpy is used
    assert rep["wheels_rc"] == 0, rep["wheels_err"]
    files = json.loads(rep["wheels_out"])
    site = rep["site"][0]
    for mod in ("scipy", "colour", "OpenEXR", "tifffile", "imagecodecs", "matplotlib", "pyproj"):
        assert files[mod].startswith(site), (mod, files[mod])
    assert rep["disable"] == ["FINISHED"] and not rep["operator_after_disable"]
    assert rep["left_classes"] == [], rep["left_classes"]
    assert rep["uninstall"] == ["FINISHED"]
    assert not (user / "extensions" / "user_default" / "ssmc_terrain").exists()
    assert rep["site_listing_after"] == [], rep["site_listing_after"]

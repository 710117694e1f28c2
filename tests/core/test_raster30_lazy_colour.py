"""Issue #30 (raster tiles' per-process overhead): `colour` (colour-science, which imports
matplotlib: ~1.3-1.6 CPU-s) is imported only where the preview / colour conversion is made
(core.files.outputs.preview_srgb), not by importing the render pipeline nor by render.json's versions."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CODE = r"""
import sys
import ssmc_addon.core.render.raster, ssmc_addon.core.files.outputs, ssmc_addon.core.scale.scaleout, ssmc_addon.core.render.deferred
import ssmc_addon.core.render.renderrun as r
v = r.versions(None)
assert 'colour' not in sys.modules, 'colour imported'
assert 'matplotlib' not in sys.modules, 'matplotlib imported'
assert 'bpy' not in sys.modules, 'bpy imported'
import colour                      # the package's own version string, after the check
assert v['colour_science'] == colour.__version__, (v['colour_science'], colour.__version__)
print('ok')
"""


def test_pipeline_and_versions_do_not_import_colour():
    p = subprocess.run([sys.executable, "-c", CODE], cwd=ROOT, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"})
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().endswith("ok")

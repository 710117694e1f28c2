"""The core must import and run without bpy (brief: a bpy-free core)."""
import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_core_module_imports_with_bpy_blocked():
    import ssmc_addon.core as core
    names = [m.name for m in pkgutil.iter_modules(core.__path__)]
    code = (
        "import sys; sys.modules['bpy'] = None\n"  # any 'import bpy' now raises ImportError
        "import importlib\n"
        f"for n in {names!r}: importlib.import_module('ssmc_addon.core.' + n)\n"
        "import ssmc_addon, ssmc_addon.cli\n"
        "assert 'bpy' not in [k for k, v in sys.modules.items() if v is not None]\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr

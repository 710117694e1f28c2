"""The core must import and run without bpy (brief: a bpy-free core)."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_core_module_imports_with_bpy_blocked():
    # every module and package, those in the core's subpackages too (pkgutil.iter_modules would
    # list a subpackage, not its modules)
    core = ROOT / "ssmc_addon" / "core"
    names = sorted(".".join(p.relative_to(core).with_suffix("").parts[:-1] if p.stem == "__init__"
                            else p.relative_to(core).with_suffix("").parts)
                   for p in core.rglob("*.py") if p.parent != core or p.stem != "__init__")
    assert len(names) > 40, names
    code = (
        "import sys; sys.modules['bpy'] = None\n"  # any 'import bpy' now raises ImportError
        "import importlib\n"
        f"for n in {names!r}: importlib.import_module('ssmc_addon.core.' + n)\n"
        "import ssmc_addon, ssmc_addon.cli\n"
        "assert 'bpy' not in [k for k, v in sys.modules.items() if v is not None]\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr

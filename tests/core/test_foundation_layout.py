"""Layout rules the installed extension depends on: inside the package every import of the package
itself is relative (installed, it is `bl_ext.<repo>.ssmc_terrain.ssmc_addon`, and a top-level
`ssmc_addon` does not exist there), the root __init__.py stays thin, the manifest is valid."""
from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_package_imports_itself_relatively():
    bad = []
    for path in sorted((ROOT / "ssmc_addon").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            bad += [f"{path.relative_to(ROOT)}:{node.lineno}: {n}" for n in names
                    if n == "ssmc_addon" or n.startswith("ssmc_addon.")]
    assert not bad, "absolute imports of ssmc_addon break the installed extension; use relative:\n" + "\n".join(bad)


def test_root_init_is_thin_and_relative():
    src = (ROOT / "__init__.py").read_text()
    code = [ln for ln in src.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert code == ["if __package__:", "    from .ssmc_addon import register, unregister  # noqa: F401"]


def test_layout_and_manifest():
    # nodes/, materials_library/, scenes/ are filled (and so created in a clone) by their owners.
    for d in ("ssmc_addon/core", "ssmc_addon/blender", "ssmc_addon/cli", "tests/core", "tests/blender"):
        assert (ROOT / d).is_dir(), d
    m = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert m["schema_version"] == "1.0.0" and m["id"] == "ssmc_terrain" and m["type"] == "add-on"
    assert m["blender_version_min"] == "4.2.0" and "files" in m["permissions"]
    from ssmc_addon import __version__
    assert m["version"] == __version__


# bpy API that is deprecated or missing on one supported series: in the Blender layer only
# blender/compat.py may touch it (a static check: a DeprecationWarning made an error inside bpy's C
# code turns into a misleading SystemError, so pytest.ini does not do that).
_DEPRECATED = {
    ".use_nodes": "compat.set_material_use_nodes / compat.ensure_compositor_tree",
    ".compositing_node_group": "compat.ensure_compositor_tree",
    "BLENDER_EEVEE_NEXT": "compat.eevee_engine_id",
    ".file_slots": "compat.file_output_add_input", ".layer_slots": "compat.file_output_add_input",
    ".base_path": "compat.file_output_set_path",
}


def test_version_specific_bpy_api_only_in_compat():
    bad = []
    for path in sorted((ROOT / "ssmc_addon" / "blender").rglob("*.py")):
        if path.name == "compat.py":
            continue
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            code = line.split("#", 1)[0]
            bad += [f"{path.relative_to(ROOT)}:{n}: {key} -> use {fix}"
                    for key, fix in _DEPRECATED.items() if key in code]
    assert not bad, "version-specific bpy API outside blender/compat.py:\n" + "\n".join(bad)

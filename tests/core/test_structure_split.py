"""Issue #26 item 3 (the split by question): the long functions stay split, fitting.py's three
modules import only downwards (fit_model <- fit_diagnostics <- fitting), classify's readers live
beside the model, not in it, and one function writes streamed tiled TIFFs. Each check reads the
source (ast), so it fails on the tree before the split (diagnose 214 lines, two TIFF writers,
readers in core.classification.classify)."""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "ssmc_addon"


def _long_functions():
    spec = importlib.util.spec_from_file_location("long_functions", ROOT / "tools" / "long_functions.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


#: The functions issue #26 named (214, 186, 159, 158, 144, 143, 141, 127 lines before) and the
#: pieces they became: none longer than this many lines (def to end, docstring included).
SPLIT_MAX_LINES = 100
SPLIT_FILES = ("core/fit/fitting.py", "core/fit/fit_model.py", "core/fit/fit_diagnostics.py", "core/materials/library_schema.py",
               "core/terrain/rasters.py", "core/render/bandkernel.py", "core/classification/classify_read.py", "blender/terrain.py")
SPLIT_NAMES = ("diagnose", "_fit_once", "_finish", "check_entry", "read_geotiff", "band_radiance",
               "_stacked_rows", "read_render", "read_generic", "build_terrain")


def test_the_split_functions_stay_short():
    lf = _long_functions()
    found = {name.rsplit(":", 1)[1]: n for n, name in lf.functions([PKG / f for f in SPLIT_FILES])}
    missing = [f for f in SPLIT_NAMES if f not in found]
    assert not missing, f"not found (renamed? update the list): {missing}"
    long = {f: found[f] for f in SPLIT_NAMES if found[f] > SPLIT_MAX_LINES}
    assert not long, f"over {SPLIT_MAX_LINES} lines again: {long}"


def test_long_functions_tool_counts_def_to_last_line(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    x = 1\n\n    return x\n\n\nclass C:\n    def g(self):\n        pass\n")
    assert _long_functions().functions([src]) == [(4, f"{src}:f"), (2, f"{src}:C.g")]


def _imports(path: Path) -> set[str]:
    """The ssmc_addon.core modules `path` imports (relative, at any level, in functions too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                out.add(node.module.split(".")[0])
            else:
                out.update(a.name for a in node.names)
    return out


@pytest.mark.parametrize("module, not_above", [
    ("fit_model", {"fitting", "fit_diagnostics", "fit_report"}),
    ("fit_diagnostics", {"fitting", "fit_report"}),
])
def test_fit_modules_import_only_downwards(module, not_above):
    got = _imports(Path(importlib.import_module(f"ssmc_addon.core.fit.{module}").__file__))
    assert not (got & not_above), f"core.{module} imports {sorted(got & not_above)}"


def test_fitting_public_surface_is_declared():
    from ssmc_addon.core.fit import fitting
    assert {"fit", "lambertian_fit", "compare_models"} <= set(fitting.__all__)
    assert all(not n.startswith("_") and hasattr(fitting, n) for n in fitting.__all__)
    # no re-export: every declared name is fitting's own (the settings / result types live in fit_model)
    assert all(getattr(getattr(fitting, n), "__module__", fitting.__name__) == fitting.__name__
               for n in fitting.__all__ if callable(getattr(fitting, n)))


def test_classify_readers_live_beside_the_model():
    from ssmc_addon.core.classification import classify, classify_read
    assert callable(classify_read.read_render) and callable(classify_read.read_generic)
    assert not hasattr(classify, "read_render") and not hasattr(classify, "read_generic")
    assert "classify_read" not in _imports(Path(classify.__file__))   # no cycle back


def _calls(path: Path, dotted: str) -> int:
    mod, attr = dotted.split(".")
    return sum(1 for node in ast.walk(ast.parse(path.read_text()))
               if isinstance(node, ast.Attribute) and node.attr == attr
               and isinstance(node.value, ast.Name) and node.value.id == mod)


def test_one_streamed_tiled_tiff_writer():
    """tifffile.TiffWriter only in core.files.cog.write_tiff_streamed; tifffile.imwrite only in
    core.terrain.rasters.write_geotiff (an in-memory array, the scene-data writer)."""
    writers = {str(f.relative_to(PKG)): _calls(f, "tifffile.TiffWriter") for f in PKG.rglob("*.py")}
    assert {f: n for f, n in writers.items() if n} == {"core/files/cog.py": 1}
    imwrite = {str(f.relative_to(PKG)): _calls(f, "tifffile.imwrite") for f in PKG.rglob("*.py")}
    assert set(f for f, n in imwrite.items() if n) == {"core/terrain/rasters.py"}


def test_band_radiance_blocking_knobs_are_one_dataclass():
    import inspect

    from ssmc_addon.core.render import bandkernel
    params = inspect.signature(bandkernel.band_radiance).parameters
    assert "blocking" in params and "out_dtype" in params
    assert not {"chunk", "rows", "dtype", "precision", "threads"} & set(params)
    b = bandkernel.Blocking()
    assert (b.chunk_samples, b.block_rows, b.threads, b.arithmetic) == (8192, None, 1, "float64")

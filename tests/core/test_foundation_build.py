"""tools/build_extension.py without building: the shipped wheel set equals the tested set, Blender's
own packages are never bundled, the staged manifest is valid TOML with the right version range,
and universal2 wheels are not bundled twice."""
from __future__ import annotations

import importlib.metadata as md
import importlib.util
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("ssmc_build_extension", ROOT / "tools" / "build_extension.py")
build = importlib.util.module_from_spec(spec)
spec.loader.exec_module(build)

SERIES_OF_THIS_PYTHON = "current" if sys.version_info[:2] >= (3, 13) else "lts"


def test_bundle_versions_equal_the_tested_venv():
    """What ships is what the tests ran with: each bundled package is installed here at that version."""
    for name, version in build.read_bundle(SERIES_OF_THIS_PYTHON):
        assert md.version(name) == version, f"{name}: bundle {version}, venv {md.version(name)}"


@pytest.mark.parametrize("series", ["current", "lts"])
def test_bundle_is_closed_under_dependencies_and_excludes_blender_packages(series):
    names = {build.normalise(n) for n, _ in build.read_bundle(series)}
    assert "numpy" not in names and not (names & build.BLENDER_SHIPS)
    assert {"scipy", "colour-science", "openexr"} <= names
    if series == SERIES_OF_THIS_PYTHON:  # the dependency closure, from installed metadata
        for name in list(names):
            for req in md.requires(name) or []:
                if "extra ==" in req:
                    continue
                dep = build.normalise(req.split(";")[0].split("[")[0].split("<")[0].split(">")[0]
                                      .split("=")[0].split("!")[0].split("~")[0].strip())
                assert dep in names or dep in build.BLENDER_SHIPS, f"{name} needs {dep}, not bundled"


def test_read_bundle_rejects_numpy_and_bad_lines(tmp_path, monkeypatch):
    (tmp_path / "requirements").mkdir()
    monkeypatch.setattr(build, "ROOT", tmp_path)
    (tmp_path / "requirements" / "bundle-x.txt").write_text("numpy==2.0\n")
    with pytest.raises(build.BuildError, match="shipped by Blender"):
        build.read_bundle("x")
    (tmp_path / "requirements" / "bundle-x.txt").write_text("scipy>=1\n")
    with pytest.raises(build.BuildError, match="line 1"):
        build.read_bundle("x")


@pytest.mark.parametrize("series", ["current", "lts"])
def test_staged_manifest(series):
    wheels = ["scipy-1-cp3-cp3-win_amd64.whl"]
    data = tomllib.loads(build.staged_manifest(series, ["linux-x64", "windows-x64"], wheels))
    _, vmin, vmax, _ = build.SERIES[series]
    assert data["schema_version"] == "1.0.0" and data["id"] == "ssmc_terrain"
    assert data["blender_version_min"] == vmin and data.get("blender_version_max") == vmax
    assert data["wheels"] == ["./wheels/scipy-1-cp3-cp3-win_amd64.whl"]
    assert data["platforms"] == ["linux-x64", "windows-x64"]
    assert len(data["permissions"]["files"]) <= 64  # Blender's limit
    src = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert src["blender_version_min"] == "4.2.0"


def test_series_ranges_are_contiguous():
    assert build.SERIES["lts"][2] == build.SERIES["current"][1]  # 4.2 <= lts < 5.1 <= current


def test_wheel_matches_and_universal2_dedupe():
    assert build.wheel_matches("python_dateutil-4.0.0-py3-none-any.whl", "python-dateutil", "4.0.0")
    assert build.wheel_matches("openexr-3.5.3-cp313-cp313-win_amd64.whl", "OpenEXR", "3.5.3")
    assert not build.wheel_matches("scipy-1.18.1-cp313-cp313-win_amd64.whl", "scipy", "1.18")
    u = Path("fonttools-4-cp313-cp313-macosx_10_13_universal2.whl")
    x = Path("fonttools-4-cp313-cp313-macosx_10_13_x86_64.whl")
    a = Path("scipy-1-cp313-cp313-macosx_14_0_arm64.whl")
    out = build.dedupe_universal2({"macos-arm64": [u, a], "macos-x64": [x], "linux-x64": [x]})
    assert out["macos-x64"] == [u] and out["macos-arm64"] == [u, a] and out["linux-x64"] == [x]


def test_source_files_leave_out_ignored_paths():
    files = build.source_files()
    assert "__init__.py" in files and "blender_manifest.toml" in files
    assert not any(f.startswith((".venv", "build/", "dist/")) or "__pycache__" in f for f in files)

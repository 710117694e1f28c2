"""Hardening round 6, item 2: tools/build_extension.py stages in a folder of its own.

What was wrong: every build staged into the fixed build/stage-<series>/ and `rmtree`d it first: a
second build of the same series at the same time removed the first one's staging while Blender's
tool was zipping it, and a folder of that name the run did not create (with a user's file in it)
was deleted. Now the staging folder is this run's own `private_tempdir` in build/
(`.stage-<series>.~<pid>-<host>~*.tmp`, removed on every exit path), the zips are built into a
private folder in the output folder and moved to their names with os.replace, and a zip name taken
by anything but an earlier zip of this extension is refused before the build.

The builds run Blender's real blender_ext.py (from the bpy wheel) on a small checkout made here
(the module's ROOT pointed at it), without wheels: `fetch_wheels` is replaced so that no network
is needed; the staging and the zips are what is tested. Overlap is made deterministic: the first
build's `blender_ext.py build` call starts a second build of the same series and finishes it first."""
import importlib.util
import shutil
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

REPO = Path(__file__).resolve().parents[2]
SERIES = "current" if sys.version_info[:2] >= (3, 13) else "lts"


def _load():
    spec = importlib.util.spec_from_file_location("ssmc_build_extension_hard6", REPO / "tools" / "build_extension.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def build(tmp_path, monkeypatch):
    mod = _load()
    root = tmp_path / "checkout"
    (root / "ssmc_addon").mkdir(parents=True)
    shutil.copy2(REPO / "blender_manifest.toml", root / "blender_manifest.toml")
    (root / "__init__.py").write_text("def register():\n    pass\n\n\ndef unregister():\n    pass\n")
    (root / "ssmc_addon" / "__init__.py").write_text("VALUE = 1\n")
    monkeypatch.setattr(mod, "ROOT", root)
    monkeypatch.setattr(mod, "fetch_wheels", lambda series, platform, offline: [])
    return mod, root


def _zip_names(z: Path) -> set:
    with zipfile.ZipFile(z) as zf:
        return {n.rsplit("/", 1)[-1] for n in zf.namelist()}


def _leftovers(folder: Path) -> list:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_hard6_a_user_folder_called_stage_survives_the_build(build, tmp_path):
    mod, root = build
    mine = root / "build" / f"stage-{SERIES}"
    mine.mkdir(parents=True)
    (mine / "notes.txt").write_text("the user's file\n")
    out = tmp_path / "dist"
    zips = mod.build_series(SERIES, ["linux-x64"], out, validate=True, offline=True)
    assert (mine / "notes.txt").read_text() == "the user's file\n"        # main: rmtree'd
    assert [z.parent for z in zips] == [out] and {"__init__.py", "blender_manifest.toml"} <= _zip_names(zips[0])
    assert sorted(p.name for p in (root / "build").iterdir()) == [f"stage-{SERIES}"]
    assert sorted(p.name for p in out.iterdir()) == [zips[0].name]


def test_hard6_two_builds_of_one_series_at_once_keep_their_own_staging(build, tmp_path, monkeypatch):
    mod, root = build
    real = mod.run_tool
    seen = {}

    def first_build_waits_for_a_second(args):
        if args[0] == "build" and "inner" not in seen:
            seen["inner"] = None                    # the second build's own call goes straight through
            seen["inner"] = mod.build_series(SERIES, ["linux-x64"], tmp_path / "dist2", validate=False, offline=True)
            src = Path(args[args.index("--source-dir") + 1])
            seen["outer_stage_kept"] = (src / "blender_manifest.toml").is_file()
        return real(args)

    monkeypatch.setattr(mod, "run_tool", first_build_waits_for_a_second)
    zips = mod.build_series(SERIES, ["linux-x64"], tmp_path / "dist1", validate=True, offline=True)
    assert seen["outer_stage_kept"]                 # main: the second build removed it; the first failed
    for z in (zips[0], seen["inner"][0]):
        assert {"__init__.py", "blender_manifest.toml"} <= _zip_names(z)
    assert not (root / "build").exists() or list((root / "build").iterdir()) == []
    assert _leftovers(tmp_path / "dist1") == [] and _leftovers(tmp_path / "dist2") == []


def test_hard6_a_failed_build_leaves_nothing(build, tmp_path, monkeypatch):
    mod, root = build

    def fails(args):
        raise mod.BuildError("blender_ext.py build failed (exit 1): made up")
    monkeypatch.setattr(mod, "run_tool", fails)
    out = tmp_path / "dist"
    with pytest.raises(mod.BuildError):
        mod.build_series(SERIES, ["linux-x64"], out, validate=False, offline=True)
    assert list((root / "build").iterdir()) == [] and list(out.iterdir()) == []


def test_hard6_a_zip_name_taken_by_a_user_file_is_refused_before_the_build(build, tmp_path, monkeypatch):
    mod, root = build
    out = tmp_path / "dist"
    out.mkdir()
    zips = mod.build_series(SERIES, ["linux-x64"], out, validate=False, offline=True)
    # an earlier zip of this extension is replaced (atomically) by a rebuild
    again = mod.build_series(SERIES, ["linux-x64"], out, validate=False, offline=True)
    assert again == zips and _leftovers(out) == []
    zips[0].unlink()
    zips[0].write_bytes(b"not a zip, the user's\n")
    called = []
    monkeypatch.setattr(mod, "run_tool", lambda args: called.append(args))
    with pytest.raises(mod.BuildError, match="not a zip of ssmc_terrain") as exc:
        mod.build_series(SERIES, ["linux-x64"], out, validate=False, offline=True)
    assert exc.value.code == 2 and called == []
    assert zips[0].read_bytes() == b"not a zip, the user's\n"
    assert sorted(p.name for p in out.iterdir()) == [zips[0].name]

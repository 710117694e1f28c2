"""Hardening round 5, items 1-2: outputs never replace inputs or a user's file.

Item 1: `classify` and `imagery` checked their output names (classes.exr, summary.json,
class_map.tif, ...) against nothing they read: a generic-layout JSON called summary.json in --out,
or a DEM called class_map.tif / chi2.tif / w_<band>.tif there, was replaced by an output. Now exit 2
naming both files, before the classification (core.files.outputs.check_names_spare_inputs).
Item 2: core.scale.scaleout.write_geotiff_streamed(workdir=None) spilled its overviews to
overview-<k>.npy in the output's folder (open_memmap "w+": a user's file of that name truncated,
then removed); now a private pid-tagged folder (core.files.atomic.private_tempdir), removed on
every exit path."""
from __future__ import annotations

import hashlib
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.scale import scaleout as S
from tests.fake_tiles import fake_tile_job

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT.parent / "shared" / "data" / "landsat5_tm_224063"
pytestmark = pytest.mark.core


def _make_layout():
    """tests/core/test_classify_generic.py's make_layout (a valid generic layout whose classification
    succeeds), loaded from its file (test modules are not importable by name: importlib mode)."""
    spec = importlib.util.spec_from_file_location("_hard5_generic", ROOT / "tests/core/test_classify_generic.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_layout


def _digest(folder: Path) -> dict:
    """{relative name: sha256} of every file under `folder` (what must stay byte-equal)."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# --- item 1: classify ---------------------------------------------------------------------------------

def test_classify_refuses_a_layout_named_summary_json_in_out(tmp_path, capsys):
    """The generic layout is DIR/summary.json and --out DIR: main replaced the layout by the summary
    (the same command with the layout renamed succeeds: shown below)."""
    layout, _ = _make_layout()(tmp_path)
    named = layout.with_name("summary.json")
    layout.rename(named)
    before = _digest(tmp_path)
    rc = main(["classify", str(named), "--out", str(tmp_path), "--codes", "12,901,902", "--snr", "1e4"])
    line = _one_line_error(capsys)
    assert rc == 2
    assert str(named) in line and "IMAGE" in line and "--out summary.json" in line, line
    assert _digest(tmp_path) == before                        # nothing replaced, nothing added
    # the same inputs under another name classify into that folder (the refusal is about the name)
    named.rename(layout)
    assert main(["classify", str(layout), "--out", str(tmp_path), "--codes", "12,901,902", "--snr", "1e4"]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["format"] == "ssmc-classify/1"


def test_classify_refuses_a_layout_dem_named_like_a_map(tmp_path, capsys):
    """The layout's DEM is DIR/class_map.tif (found only once the layout is read): refused before
    the classification, naming the DEM and the output."""
    layout, _ = _make_layout()(tmp_path)
    (tmp_path / "dem.tif").rename(tmp_path / "class_map.tif")
    doc = json.loads(layout.read_text())
    doc["dem"] = "class_map.tif"
    layout.write_text(json.dumps(doc))
    before = _digest(tmp_path)
    rc = main(["classify", str(layout), "--out", str(tmp_path), "--codes", "12,901,902", "--snr", "1e4"])
    line = _one_line_error(capsys)
    assert rc == 2
    assert "LAYOUT dem" in line and str(tmp_path / "class_map.tif") in line and "--out class_map.tif" in line, line
    assert _digest(tmp_path) == before


def test_classify_refuses_a_band_file_named_like_an_output_through_a_link(tmp_path, capsys):
    """The layout's band GeoTIFF is a symbolic link to --out's confidence_map.tif: the same file by
    inode (another name), refused naming the band entry and the output."""
    layout, _ = _make_layout()(tmp_path)
    doc = json.loads(layout.read_text())
    src = tmp_path / doc["bands"][0]["file"]
    out = tmp_path / "out"
    out.mkdir()
    shutil.move(src, out / "confidence_map.tif")
    src.symlink_to(out / "confidence_map.tif")
    before = _digest(out)
    rc = main(["classify", str(layout), "--out", str(out), "--codes", "12,901,902", "--snr", "1e4"])
    line = _one_line_error(capsys)
    assert rc == 2 and "LAYOUT bands[0].file" in line and "--out confidence_map.tif" in line, line
    assert _digest(out) == before


def test_classify_tiled_refuses_the_layout_as_its_summary(tmp_path, capsys):
    import distributed  # noqa: F401  (pinned: a missing one fails)
    layout, _ = _make_layout()(tmp_path)
    named = layout.with_name("summary.json")
    layout.rename(named)
    before = _digest(tmp_path)
    rc = main(["classify", str(named), "--out", str(tmp_path), "--codes", "12,901,902", "--snr", "1e4",
               "--tiles", "2x2", "--local-workers", "1"])
    line = _one_line_error(capsys)
    assert rc == 2 and "IMAGE" in line and "--out summary.json" in line, line
    assert _digest(tmp_path) == before


# --- item 1: imagery ----------------------------------------------------------------------------------

needs_scene = pytest.mark.skipif(not SCENE.is_dir(), reason="the shared Landsat scene is not here")


@needs_scene
@pytest.mark.parametrize("name", ["chi2.tif", "w_B3.tif", "summary.json"])
def test_imagery_refuses_a_dem_named_like_an_output(tmp_path, capsys, name):
    """--dem is --out's chi2.tif / w_B3.tif (a per-band name, known once the product is read) /
    summary.json: main replaced the DEM by that output at the end of the run."""
    out = tmp_path / "out"
    out.mkdir()
    dem = out / name
    shutil.copyfile(SCENE / "srtm_dem.tif", dem)
    before = _digest(out)
    rc = main(["imagery", str(SCENE), "--dem", str(dem), "--out", str(out)])
    line = _one_line_error(capsys)
    assert rc == 2 and f"--dem ({dem})" in line and f"--out {name}" in line, line
    assert _digest(out) == before


@needs_scene
def test_imagery_refuses_an_atmosphere_file_named_summary_json(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    atm = out / "summary.json"
    atm.write_text('{"aod500": 0.1}\n')
    before = _digest(out)
    rc = main(["imagery", str(SCENE), "--dem", str(SCENE / "srtm_dem.tif"), "--out", str(out),
               "--atmosphere", str(atm)])
    line = _one_line_error(capsys)
    assert rc == 2 and "--atmosphere" in line and "--out summary.json" in line, line
    assert _digest(out) == before


# --- item 2: the streamed mosaic's overview spill -----------------------------------------------------

def _users_files(folder: Path) -> dict:
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(7)
    np.save(folder / "overview-1.npy", rng.uniform(size=(3, 4)))       # a user's arrays of those names
    (folder / "overview-2.npy").write_bytes(b"not ours" * 100)
    return _digest(folder)


def test_streamed_mosaic_spares_a_users_overview_files(tmp_path):
    import tifffile
    plan, tiles_dir, image = fake_tile_job(tmp_path, holes=False)
    out = tmp_path / "out"
    before = _users_files(out)
    S.write_geotiff_streamed(out / "radiance.tif", plan, tiles_dir, ["b0", "b1"])     # workdir left out
    after = _digest(out)
    assert {k: after[k] for k in before} == before                # byte-equal
    assert sorted(after) == ["overview-1.npy", "overview-2.npy", "radiance.tif"]   # no spill left
    with tifffile.TiffFile(out / "radiance.tif") as tif:
        assert [p.shape for p in tif.pages] == [(520, 600, 2), (260, 300, 2), (130, 150, 2)]
        np.testing.assert_array_equal(tif.pages[0].asarray(), image)


def test_streamed_mosaic_spill_removed_on_error(tmp_path, monkeypatch):
    """The writer fails after the first overview was spilled: the user's files stay byte-equal and
    nothing of the spill is left (the caller's staging folder owns the half-written TIFF)."""
    from ssmc_addon.core.files import cog
    plan, tiles_dir, _ = fake_tile_job(tmp_path, holes=False)
    out = tmp_path / "out"
    before = _users_files(out)
    real = cog.write_tiff_streamed

    def failing(path, levels, **kw):
        for _seg in levels[0][1]:                 # stream all of level 0 (fills the first spill map)
            pass
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(cog, "write_tiff_streamed", failing)
    with pytest.raises(OSError, match="No space"):
        S.write_geotiff_streamed(out / "radiance.tif", plan, tiles_dir, ["b0", "b1"])
    monkeypatch.setattr(cog, "write_tiff_streamed", real)
    assert _digest(out) == before
    assert sorted(p.name for p in out.iterdir()) == ["overview-1.npy", "overview-2.npy"]


@needs_scene
def test_imagery_refuses_a_product_band_linked_to_an_output(tmp_path, capsys):
    """The Level-1 folder's B3 GeoTIFF is a symbolic link to --out's w_B3.tif (found once the MTL
    and the bands are read): refused naming the band and the output, the file byte-equal."""
    prod = tmp_path / "product"
    shutil.copytree(SCENE, prod)
    for p in prod.iterdir():
        p.chmod(0o644)
    out = tmp_path / "out"
    out.mkdir()
    band = prod / "LT52240631988227CUB02_B3.TIF"
    shutil.move(band, out / "w_B3.tif")
    band.symlink_to(out / "w_B3.tif")
    before = _digest(out)
    rc = main(["imagery", str(prod), "--dem", str(SCENE / "srtm_dem.tif"), "--out", str(out)])
    line = _one_line_error(capsys)
    assert rc == 2 and "PRODUCT FILE_NAME_BAND_3" in line and "--out w_B3.tif" in line, line
    assert _digest(out) == before


def test_imagery_inputs_of_a_folder_are_its_mtl_not_earlier_outputs(tmp_path):
    """--out the product folder, run twice: the first run's summary.json there is not an input of
    the second (only the MTL, and the band files it names once read)."""
    from ssmc_addon.cli.cmd_imagery import _inputs
    (tmp_path / "X_MTL.txt").write_text("GROUP = L1_METADATA_FILE\n")
    (tmp_path / "summary.json").write_text("{}\n")
    (tmp_path / "class_map.tif").write_bytes(b"II*\x00")
    ins = _inputs(tmp_path, tmp_path / "dem.tif", None, None, None, ())
    assert [(lb, p.name) for lb, p in ins] == [("PRODUCT", "X_MTL.txt"), ("--dem", "dem.tif")]

"""A tiled render of a whole image over the size budget (each tile within it) is not refused by the
command's input check (core.files.outputs.check_outputs_spare_inputs loads the scene before
run_tiled): run_tiled budgets per tile, so the check loads the scene as run_tiled does."""
import shutil
from pathlib import Path

from ssmc_addon.cli import main
from ssmc_addon.core.scale import scaleout

ROOT = Path(__file__).resolve().parents[2]


def _scene(tmp_path, w, h):
    shutil.copytree(ROOT / "scenes" / "jacksboro", tmp_path / "jacksboro")   # the scene's data beside it
    s = (ROOT / "scenes" / "jacksboro.toml").read_text(encoding="utf-8")
    s = s.replace("resolution = [256, 272]", f"resolution = [{w}, {h}]")
    p = tmp_path / "big.toml"
    p.write_text(s, encoding="utf-8")
    return p


def test_tiled_render_of_an_image_over_the_budget_reaches_run_tiled(tmp_path, monkeypatch, capsys):
    scene = _scene(tmp_path, 8192, 8192)           # 67 Mpx x 10 bands: over the whole-image budget
    assert main(["render", str(scene), "--out", str(tmp_path / "plain")]) == 2   # untiled: refused
    assert "size budget" in capsys.readouterr().err
    calls = []
    monkeypatch.setattr(scaleout, "run_tiled", lambda *a, **k: calls.append((a, k)))
    assert main(["render", str(scene), "--out", str(tmp_path / "o"), "--tiles", "8x8",
                 "--local-workers", "2"]) == 0
    assert len(calls) == 1 and "allow_large" not in (calls[0][1].get("overrides") or {}).get("render", {})


def test_tiled_render_still_refuses_an_output_named_as_its_dem(tmp_path, capsys):
    scene = _scene(tmp_path, 8192, 8192)
    s = scene.read_text(encoding="utf-8").replace("[output]", '[output]\nexr = "dem.exr"', 1)
    if "[output]" not in scene.read_text(encoding="utf-8"):
        s += '\n[output]\nexr = "dem.exr"\n'
    scene.write_text(s, encoding="utf-8")
    dem_dir = tmp_path / "jacksboro"
    before = (dem_dir / "dem.tif").read_bytes()
    assert main(["render", str(scene), "--out", str(dem_dir), "--tiles", "8x8", "--local-workers", "2"]) == 2
    assert "dem.tif" in capsys.readouterr().err and (dem_dir / "dem.tif").read_bytes() == before

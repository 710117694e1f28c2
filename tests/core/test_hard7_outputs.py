"""Hardening round 7, item 2 (data loss): a file in --out under an output's name that no run of ours
wrote was replaced. `render --out D` with the user's own D/radiance.exr (or render.json) rendered and
replaced it; a folder called D/preview.png was moved aside and removed with everything in it. The
same for classify (class_map.tif, summary.json, ...) and imagery, whose output sets are published by
the same helper (core.files.atomic.OutputRun.publish). Now a name already in the folder is replaced
only when an earlier output set of ours there lists it (its render.json / summary.json "files":
core.files.atomic.check_outputs_ours), checked before the work (core.files.outputs'
check_outputs_spare_inputs / check_names_spare_inputs) and again by publish itself; exit 2 naming
the file, the user's file untouched, nothing rendered. A re-render into the folder still replaces
its own earlier outputs."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import pytest

from ssmc_addon.core.files import atomic
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.errors import SSMCInputError
from tests.scaleout_scene import make_scene


def _render(scene, out, tmp_path):
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)],
                          capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(ROOT_DIR), TMPDIR=str(sys_tmp)))


def _tree(d):
    """{relative path: sha256 or 'dir'} of everything under d."""
    out = {}
    for p in sorted(d.rglob("*")):
        out[str(p.relative_to(d))] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "s", n=16, extra='method = "raster"\n')


@pytest.mark.parametrize("name", ["radiance.exr", "render.json", "preview.png", "radiance.tif"])
def test_render_refuses_a_users_file_under_an_output_name(tmp_path, scene, name):
    out = tmp_path / "out"
    out.mkdir()
    (out / name).write_bytes(b"the user's own file, not an ssmc output\n")
    before = _tree(out)
    r = _render(scene, out, tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr      # refused before any render line
    assert str(out / name) in lines[0] and "never replaces a file it did not make" in lines[0], lines[0]
    assert _tree(out) == before                                            # untouched, nothing added


def test_render_refuses_a_folder_under_an_output_name(tmp_path, scene):
    out = tmp_path / "out"
    (out / "preview.png").mkdir(parents=True)
    (out / "preview.png" / "holiday.jpg").write_bytes(b"\xff\xd8 a photo")
    before = _tree(out)
    r = _render(scene, out, tmp_path)
    assert r.returncode == 2, r.stderr
    assert "is a folder" in r.stderr and str(out / "preview.png") in r.stderr, r.stderr
    assert _tree(out) == before


def test_rerender_replaces_its_own_outputs(tmp_path, scene):
    out = tmp_path / "out"
    assert _render(scene, out, tmp_path).returncode == 0
    first = _tree(out)
    assert sorted(first) == ["preview.png", "radiance.exr", "radiance.tif", "render.json", "render.stac.json"]
    r = _render(scene, out, tmp_path)
    assert r.returncode == 0, r.stderr
    assert sorted(_tree(out)) == sorted(first)
    assert _tree(out)["render.json"] != first["render.json"]              # replaced (its created_utc / timings)


def test_rerender_refuses_an_output_the_set_does_not_list(tmp_path, scene):
    """An earlier set without the COG ([output] products = ["exr"]) does not list radiance.tif: a
    user's radiance.tif put there since is not ours, and the default products would write one."""
    out = tmp_path / "out"
    only_exr = make_scene(tmp_path / "s2", n=16, extra='method = "raster"\n[output]\nproducts = ["exr"]\n')
    assert _render(only_exr, out, tmp_path).returncode == 0
    (out / "radiance.tif").write_bytes(b"mine")
    r = _render(scene, out, tmp_path)
    assert r.returncode == 2 and str(out / "radiance.tif") in r.stderr, r.stderr
    assert (out / "radiance.tif").read_bytes() == b"mine"


def test_publish_itself_refuses_a_users_file(tmp_path):
    """The shared writer, whoever calls it without the early check: nothing published, the user's
    file byte-identical, the run's own folder removed."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": true}\n')
    with pytest.raises(SSMCInputError) as ei:
        with atomic.output_run(out, what="test") as run:
            (run.staging / "a.tif").write_bytes(b"new")
            (run.staging / "summary.json").write_text('{"files": ["a.tif", "summary.json"]}\n')
            run.publish(["a.tif", "summary.json"])
    assert str(out / "summary.json") in str(ei.value)
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert (out / "summary.json").read_text() == '{"mine": true}\n'


def test_publish_replaces_a_set_it_published(tmp_path):
    out = tmp_path / "out"
    for k in range(2):
        with atomic.output_run(out, what="test") as run:
            (run.staging / "a.tif").write_bytes(b"v%d" % k)
            (run.staging / "summary.json").write_text('{"files": ["a.tif", "summary.json"]}\n')
            run.publish(["a.tif", "summary.json"])
    assert (out / "a.tif").read_bytes() == b"v1"


def test_a_record_that_does_not_list_itself_is_not_ours(tmp_path):
    """A user's JSON that happens to have a "files" list is no record of ours unless it names itself."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"files": ["a.tif"]}\n')
    (out / "a.tif").write_bytes(b"mine")
    assert atomic.foreign_outputs(out, ["a.tif", "summary.json"]) == ["a.tif", "summary.json"]


def test_classify_refuses_a_users_map_before_classifying(tmp_path, scene, capsys):
    from ssmc_addon.cli import main
    r = _render(scene, tmp_path / "r", tmp_path)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "k"
    out.mkdir()
    (out / "class_map.tif").write_bytes(b"my own class map")
    rc = main(["classify", str(tmp_path / "r" / "radiance.exr"), "--out", str(out), "--snr", "100"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert str(out / "class_map.tif") in err and "never replaces" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["class_map.tif"]
    assert (out / "class_map.tif").read_bytes() == b"my own class map"

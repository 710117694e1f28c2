"""Issue #30 / tests26: every attempt of a tile records its outcome with its attempt id
(core.scale.scaleout.mark_attempt / record_outcome), and the mosaic uses exactly one successful attempt
per tile (core.scale.scaleout.tile_attempts): a second successful render of a tile is a reported
duplicate, not a failed attempt; two attempts claiming the tile, or a folder no attempt of this
run made, stop the job. The files are made here as run_tile and blender.tile_render make them."""
import json
import os

import pytest

from ssmc_addon.core.scale import scaleout as so


def _tile_folder(tiles, key, attempt_id):
    d = tiles / key
    d.mkdir()
    (d / "render.json").write_text("{}\n")
    (d / so.TILE_ATTEMPT_FILE).write_text(json.dumps({"attempt": attempt_id}) + "\n")


@pytest.fixture
def dirs(tmp_path):
    tiles, att = tmp_path / "tiles", tmp_path / "attempts"
    tiles.mkdir()
    att.mkdir()
    return tiles, att, {"key": "k0", "attempts_dir": str(att)}


def test_attempt_ids_are_distinct_and_name_the_tile(dirs):
    tiles, att, spec = dirs
    a, b = so.mark_attempt(spec), so.mark_attempt(spec)
    assert a != b and a.startswith("k0.") and b.startswith("k0.")
    assert int(a.split(".")[1]) == os.getpid()
    assert sorted(p.name for p in att.iterdir()) == sorted([a, b])
    so.record_outcome(spec, a, "failed")
    assert so.count_attempts(att, "k0") == 2            # outcome marks are not attempts


def test_duplicate_success_is_reported_not_failed(dirs):
    tiles, att, spec = dirs
    killed = so.mark_attempt(spec)                       # a killed worker: no outcome
    won = so.mark_attempt(spec)
    _tile_folder(tiles, "k0", won)
    so.record_outcome(spec, won, "committed")
    dup = so.mark_attempt(spec)                          # rendered again, found the tile committed
    so.record_outcome(spec, dup, "duplicate")
    bad = so.mark_attempt(spec)
    so.record_outcome(spec, bad, "failed")
    r = so.tile_attempts(tiles, att, "k0")
    assert r["attempts"] == 4
    assert r["used"] == won
    assert r["duplicate"] == [dup]
    assert sorted(r["failed"]) == sorted([killed, bad])


def test_committed_then_killed_is_the_used_attempt(dirs):
    tiles, att, spec = dirs
    a = so.mark_attempt(spec)                            # committed the folder, killed before its mark
    _tile_folder(tiles, "k0", a)
    r = so.tile_attempts(tiles, att, "k0")
    assert (r["attempts"], r["used"], r["duplicate"], r["failed"]) == (1, a, [], [])


def test_two_committed_attempts_stop_the_job(dirs):
    tiles, att, spec = dirs
    a, b = so.mark_attempt(spec), so.mark_attempt(spec)
    _tile_folder(tiles, "k0", a)
    so.record_outcome(spec, a, "committed")
    so.record_outcome(spec, b, "committed")
    with pytest.raises(RuntimeError, match="committing"):
        so.tile_attempts(tiles, att, "k0")


def test_folder_of_no_attempt_of_this_run_stops_the_job(dirs):
    tiles, att, spec = dirs
    so.mark_attempt(spec)
    _tile_folder(tiles, "k0", "k0.1.2")                 # not one of this run's attempts
    with pytest.raises(RuntimeError, match="not one of this run"):
        so.tile_attempts(tiles, att, "k0")
    (tiles / "k0" / so.TILE_ATTEMPT_FILE).unlink()       # a folder that names no attempt
    with pytest.raises(RuntimeError, match="does not name"):
        so.tile_attempts(tiles, att, "k0")


def test_unknown_outcome_refused(dirs):
    _tiles, _att, spec = dirs
    with pytest.raises(ValueError):
        so.record_outcome(spec, so.mark_attempt(spec), "maybe")

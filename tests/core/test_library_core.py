"""core.materials.library: bundled entries, layering and shadowing, params(bands), writing, kill test."""
from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.cli import main
from ssmc_addon.core.materials import library_schema as schema
from ssmc_addon.core.materials.library import (ENV_VAR, Entry, load_library, read_entry_file, render_entry,
                                               write_entry)
from ssmc_addon.core.files.paths import LIBRARY_DIR
from ssmc_addon.core.physics.spectral import BandSet
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = Path(__file__).resolve().parent / "data" / "library_valid" / "07001_fixture.toml"
PAPER_SURFACES = ["Clean asphalt drive", "Twist texture rug", "Rosemary bush top", "Garden dirt",
                  "Mica flecked flat stone", "Flat brown sand stone", "Composite roof shingle",
                  "Card board", "New cement roadway", "Worn asphalt road with oil", "Cut grass"]


@pytest.fixture(autouse=True)
def _no_user_env(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)


def fixture_doc(code=7001, name="Fixture"):
    d = tomllib.loads(FIXTURE.read_text())
    d["code"] = code
    d["name"] = name
    return d


def test_bundled_library_has_the_papers_surfaces_and_test_materials(capsys):
    assert main(["library", "list", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["count"] >= 16
    names = [e["name"] for e in out["entries"]]
    for n in PAPER_SURFACES + ["Playa"]:
        assert n in names
    synthetic = [e for e in out["entries"] if e["class"] == "synthetic"]
    assert {"Test: near-Lambertian", "Test: strong backscatterer", "Test: mirror-like glint",
            "Test: black body"} <= {e["name"] for e in synthetic}
    assert main(["library", "validate"]) == 0


def test_bundled_entries_cover_0p4_to_2p4_um_and_say_where_numbers_come_from():
    lib = load_library()
    spectral = [e for e in lib if e.w_kind == "spectral"]
    assert len(spectral) >= 11
    for e in spectral:
        wl = e.wavelengths_um
        assert wl[0] <= 0.4 and wl[-1] >= 2.4 and wl.size <= 100
        pw = e.provenance["w"]
        assert "earthlib" in pw["source"] and "licence" in pw and "exact inversion" in pw["method"]
        assert len(pw["uncertainty"]) == wl.size
    for e in lib:
        for k, p in e.provenance.items():
            assert p["source"] and p["method"]
            assert not p["nominal"] or len(p["reasoning"]) > 25
    bb = lib.get(904).params()
    assert bb.w.tolist() == [0.0] and bb.temperature_k == 300.0


def test_get_unknown_code_and_contract():
    lib = load_library()
    with pytest.raises(SSMCInputError) as ei:
        lib.get(31999)
    assert ei.value.field == "code" and ei.value.entry == 31999
    assert lib.get("4").name == "Garden dirt"
    assert lib.codes() == sorted(lib.codes()) and [e.code for e in lib] == lib.codes()
    e = lib.get(4)
    assert (e.code, e.klass, e.source_file.parent) == (4, "soil", LIBRARY_DIR)
    with pytest.raises(SSMCInputError):
        lib.get(True)


def test_params_resampled_to_bands():
    e = load_library().get(11)  # cut grass: red edge between 0.67 and 0.8 um
    bands = BandSet.gaussian([0.55, 0.67, 0.86, 1.6], [0.04, 0.03, 0.03, 0.09],
                             names=["green", "red", "nir", "swir"])
    p = e.params(bands)
    assert p.w.shape == (4,)
    assert p.w[2] > 2 * p.w[1]  # vegetation: NIR albedo far above red
    own = e.params()
    assert own.w.shape == e.wavelengths_um.shape
    # a narrow band between two table wavelengths (where the table is linear) returns the linear
    # interpolation: exact up to the trapezoid rule's rounding (1e-12)
    nb = BandSet.gaussian([1.025], 0.002)
    assert e.params(nb).w[0] == pytest.approx(np.interp(1.025, e.wavelengths_um, own.w), abs=1e-12)
    # constant-w entries broadcast to any band set
    assert load_library().get(902).params(bands).w.tolist() == [0.6] * 4


def test_named_band_entry(tmp_path):
    d = fixture_doc()
    d["params"]["w"] = {"bands": {"red": 0.3, "nir": 0.6}}
    path = write_entry(d, tmp_path)
    e = load_library([tmp_path], include_bundled=False).get(7001)
    assert e.params().w.tolist() == [0.3, 0.6]
    bs = BandSet.gaussian([0.86, 0.65], 0.03, names=["nir", "red"])
    assert e.params(bs).w.tolist() == [0.6, 0.3]
    with pytest.raises(SSMCInputError) as ei:
        e.params(BandSet.gaussian([0.5], 0.03, names=["green"]))
    assert ei.value.field == "params.w.bands" and ei.value.file == str(path)


def test_layering_env_var_and_shadowing(tmp_path, monkeypatch):
    user = tmp_path / "user"
    user.mkdir()
    write_entry(fixture_doc(7001, "Mine"), user)
    lib = load_library([user])
    assert lib.get(7001).layer == "user" and len(lib) == len(load_library()) + 1
    # env var layer
    monkeypatch.setenv(ENV_VAR, str(user))
    assert load_library().get(7001).layer == "env"
    monkeypatch.delenv(ENV_VAR)
    # shadowing a bundled code is an error unless allowed
    write_entry(fixture_doc(4, "My dirt"), user)
    with pytest.raises(SSMCInputError, match="shadows the bundled entry") as ei:
        load_library([user])
    assert ei.value.entry == 4 and ei.value.field == "code"
    lib = load_library([user], allow_shadow=True)
    assert lib.get(4).name == "My dirt" and lib.shadowed[0][0] == 4
    # the same code in two user layers: also shadowing
    other = tmp_path / "other"
    other.mkdir()
    write_entry(fixture_doc(7001, "Theirs"), other)
    with pytest.raises(SSMCInputError, match="shadows"):
        load_library([other, user], allow_shadow=False)
    assert load_library([other, user], allow_shadow=True).get(7001).name == "Theirs"  # first path wins


def test_write_entry_refuses_overwrite_and_roundtrips(tmp_path):
    d = fixture_doc()
    p = write_entry(d, tmp_path)
    assert p.name == "07001_fixture.toml"
    back, errs = read_entry_file(p)
    assert not errs and back["params"]["w"] == d["params"]["w"]
    d2 = copy.deepcopy(d)
    d2["name"] = "Renamed"
    with pytest.raises(SSMCInputError, match="refusing to overwrite") as ei:
        write_entry(d2, tmp_path)
    assert ei.value.entry == 7001
    assert read_entry_file(p)[0]["name"] == "Fixture"
    assert write_entry(d2, tmp_path, overwrite=True) == p  # same file for the same code
    assert read_entry_file(p)[0]["name"] == "Renamed"
    with pytest.raises(SSMCInputError, match="refusing to overwrite"):
        write_entry(d2, p)
    # invalid entries are never written
    bad = copy.deepcopy(d)
    bad["params"]["h"] = -1
    with pytest.raises(SSMCInputError, match="h > 0"):
        write_entry(bad, tmp_path / "new.toml")
    assert not (tmp_path / "new.toml").exists()
    # numpy values are accepted
    d3 = fixture_doc(7002, "Numpy")
    d3["params"]["w"]["value"] = np.array(d3["params"]["w"]["value"])
    write_entry(d3, tmp_path)


def test_write_failure_leaves_previous_library_intact(tmp_path, monkeypatch):
    from ssmc_addon.core.files import atomic
    write_entry(fixture_doc(), tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", boom)
    d = fixture_doc()
    d["name"] = "Changed"
    with pytest.raises(OSError):
        write_entry(d, tmp_path, overwrite=True)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


_KILL_CHILD = r"""
import os, signal, sys, tomllib
sys.path.insert(0, sys.argv[1])
from ssmc_addon.core.files import atomic
from ssmc_addon.core.materials.library import write_entry
stage, lib, fixture = sys.argv[2], sys.argv[3], sys.argv[4]
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
real_replace, real_fsync, real_fdopen, real_mkstemp = (atomic.os.replace, atomic.os.fsync,
                                                       atomic.os.fdopen, atomic.tempfile.mkstemp)
if stage == "after_mkstemp":
    atomic.tempfile.mkstemp = lambda *a, **k: (real_mkstemp(*a, **k), die())[0]
elif stage == "mid_write":
    class Half:
        def __init__(self, fh): self.fh = fh
        def __enter__(self): return self
        def __exit__(self, *a): return False
        def write(self, data):
            self.fh.write(data[: len(data) // 2]); self.fh.flush(); die()
        def __getattr__(self, k): return getattr(self.fh, k)
    atomic.os.fdopen = lambda fd, mode: Half(real_fdopen(fd, mode))
elif stage == "before_fsync":
    atomic.os.fsync = lambda fd: die()
elif stage == "before_replace":
    atomic.os.replace = lambda a, b: die()
elif stage == "after_replace":
    atomic.os.replace = lambda a, b: (real_replace(a, b), die())
d = tomllib.loads(open(fixture).read())
d["name"] = "New version"
d["params"]["h"] = 0.5
write_entry(d, lib, overwrite=True)
print("not killed")
"""


@pytest.mark.parametrize("stage", ["after_mkstemp", "mid_write", "before_fsync", "before_replace",
                                   "after_replace"])
def test_kill_at_any_point_of_a_write_leaves_the_library_intact(tmp_path, stage):
    """SIGKILL the writing process at each step of the atomic write: the library always loads and
    the entry is the complete old version (killed before the rename) or the complete new one."""
    lib_dir = tmp_path / "lib"
    lib_dir.mkdir()
    p = write_entry(fixture_doc(), lib_dir)
    old = p.read_bytes()
    r = subprocess.run([sys.executable, "-c", _KILL_CHILD, str(ROOT), stage, str(lib_dir), str(p)],
                       capture_output=True, text=True)
    assert r.returncode == -signal.SIGKILL, r.stderr
    lib = load_library([lib_dir], include_bundled=False, env=False)
    e = lib.get(7001)
    if stage == "after_replace":
        assert (e.name, e.raw_params["h"]) == ("New version", 0.5)
    else:
        assert p.read_bytes() == old and e.name == "Fixture"
    assert [q.name for q in lib_dir.iterdir() if not q.name.startswith(".")] == [p.name]


def test_toml_writer_escapes_and_refuses_nonfinite():
    doc = {"a": 'quote " back \\ tab \t nl \n ctrl \x01 é', "b": [1.0, 2, True], "c": {"d e": 1e-300}}
    back = tomllib.loads(schema.dumps_toml(doc))
    assert back == doc
    with pytest.raises(ValueError):
        schema.dumps_toml({"x": float("nan")})


_scalars = st.one_of(st.booleans(), st.integers(-2 ** 63, 2 ** 63 - 1),
                     st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
_keys = st.text(min_size=1, max_size=8)


@settings(max_examples=80, deadline=None)
@given(st.dictionaries(_keys, st.one_of(_scalars, st.lists(st.floats(allow_nan=False, allow_infinity=False),
                                                          max_size=30),
                                        st.dictionaries(_keys, _scalars, max_size=4)), max_size=6))
def test_toml_writer_roundtrip_property(doc):
    """What the writer writes, tomllib reads back identically (floats by repr: bit-exact)."""
    assert tomllib.loads(schema.dumps_toml(doc)) == doc


def test_render_entry_is_what_is_read(tmp_path):
    data, text = render_entry(fixture_doc())
    assert schema.check_entry(tomllib.loads(text))[0] == data
    assert text.startswith("# SSMC materials library entry, schema v1")


def test_cli_add_toml_and_refusals(tmp_path, capsys):
    user = tmp_path / "user"
    user.mkdir()
    src = tmp_path / "mine.toml"
    src.write_text(schema.dumps_toml(fixture_doc(7100, "Added")))
    assert main(["library", "add", str(src), "--to", str(user)]) == 0
    assert (user / "07100_added.toml").exists()
    capsys.readouterr()
    assert main(["library", "add", str(src), "--to", str(user), "--path", str(user)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["library", "add", str(src), "--to", str(user), "--path", str(user), "--overwrite"]) == 0
    shadow = tmp_path / "shadow.toml"
    shadow.write_text(schema.dumps_toml(fixture_doc(3, "Not rosemary")))
    assert main(["library", "add", str(shadow), "--to", str(user)]) == 2
    assert "--allow-shadow" in capsys.readouterr().err
    assert not (user / "00003_not_rosemary.toml").exists()
    assert main(["library", "add", str(src)]) == 2  # no --to and no SSMC_LIBRARY_PATH
    assert "--to" in capsys.readouterr().err
    assert main(["library", "show", "7100", "--path", str(user), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["entry"]["name"] == "Added"


def test_albedo_averaging_option():
    """average='albedo' averages r_h(lambda) and inverts: for a band where w is constant the two
    agree exactly; across the red edge they differ (w is not linear in r_h)."""
    from ssmc_addon.core.materials.library import MU0_LAB_DEFAULT, r_h
    from ssmc_addon.core.physics.spectral import resample
    e = load_library().get(11)
    bands = BandSet.gaussian([0.72, 1.025], [0.04, 0.002], names=["edge", "flat"])
    a = e.params(bands, average="albedo").w
    wl, w = e.wavelengths_um, np.array(e.raw_params["w"]["value"])
    expect_edge = resample(wl, r_h(w, MU0_LAB_DEFAULT), bands[:1])[0]
    # 1e-9: core.physics.hfunc evaluates a single w by its own column and arrays by the 2-D table; the two
    # agree to ~1e-10 (well inside its stated 2e-7), so a scalar re-evaluation differs at that level
    assert r_h(a[0], MU0_LAB_DEFAULT) == pytest.approx(expect_edge, abs=1e-9)
    assert abs(a[0] - e.params(bands).w[0]) > 1e-3
    with pytest.raises(SSMCInputError):
        e.params(bands, average="median")


@pytest.mark.parametrize("b0, field", [
    ({"wavelength_um": [0.4, 2.4], "value": [0.5, 0.6]}, "params.b0.wavelength_um"),
    ({"bands": {"red": 0.5}}, "params.b0"),
])
def test_tabulated_b0_must_match_w(b0, field):
    d = fixture_doc()
    d["params"]["b0"] = b0
    d["provenance"]["b0"] = {"source": "test", "method": "test", "nominal": False}
    _, errs = schema.check_entry(d, "x.toml")
    assert [e.field for e in errs] == [field]
    ok = fixture_doc()
    ok["params"]["b0"] = {"wavelength_um": ok["params"]["w"]["wavelength_um"],
                          "value": [0.5] * len(ok["params"]["w"]["value"])}
    ok["provenance"]["b0"] = {"source": "test", "method": "test", "nominal": False}
    data, errs = schema.check_entry(ok, "x.toml")
    assert not errs
    assert Entry(data).params().b0.shape == Entry(data).params().w.shape

"""core.materials.previews (issue #18): thumbnail cache keys, cache folder, search / class filter, face
counts and the viewport colour, without Blender."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.core.materials import previews as P
from ssmc_addon.core.materials.library import load_library, r_h


@pytest.fixture(scope="module")
def lib():
    return load_library()


def _edited(entry, **params):
    data = dict(entry.data)
    data["params"] = {**entry.data["params"], **params}
    return dataclasses.replace(entry, data=data)


def test_hash_is_stable_and_follows_content(lib):
    e = lib.get(4)
    assert P.entry_hash(e) == P.entry_hash(lib.get(4))
    assert P.entry_hash(_edited(e, h=0.07)) != P.entry_hash(e)
    assert P.entry_hash(e, {**P.RECIPE, "samples": 8}) != P.entry_hash(e)       # a new recipe rebuilds
    assert len({P.entry_hash(x) for x in lib}) == len(lib)


def test_thumbnail_names_are_plain_and_stale_ones_found(lib, tmp_path):
    e = lib.get(12)
    name = P.thumbnail_name(e)
    assert name.startswith("00012_") and name.endswith(".png") and "/" not in name
    (tmp_path / name).write_bytes(b"")
    (tmp_path / "00012_0123456789abcdef.png").write_bytes(b"")
    (tmp_path / "00011_0123456789abcdef.png").write_bytes(b"")
    assert [p.name for p in P.stale_thumbnails(tmp_path, e)] == ["00012_0123456789abcdef.png"]


def test_cache_dir_env_and_platform(tmp_path, monkeypatch):
    assert P.cache_dir({P.ENV_CACHE: str(tmp_path)}) == tmp_path
    monkeypatch.setattr(P.sys, "platform", "linux")
    assert P.cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "ssmc" / "previews"
    monkeypatch.setattr(P.sys, "platform", "win32")
    assert P.cache_dir({"LOCALAPPDATA": str(tmp_path)}) == tmp_path / "ssmc" / "previews"


def test_filter_by_code_name_class(lib):
    codes = lambda es: [e.code for e in es]  # noqa: E731
    assert codes(P.filter_entries(lib)) == sorted(lib.codes())
    assert codes(P.filter_entries(lib, "ASPHALT")) == [1, 10]
    assert codes(P.filter_entries(lib, "90")) == [901, 902, 903, 904]
    assert codes(P.filter_entries(lib, "", "vegetation")) == [3, 11]
    assert codes(P.filter_entries(lib, "veget")) == [3, 11]                     # class text matches too
    assert codes(P.filter_entries(lib, "grass", "soil")) == []


def test_code_counts_edges():
    assert P.code_counts([]) == []
    assert P.code_counts([4, 4, -1, 12, -1, -1]) == [(-1, 3), (4, 2), (12, 1)]
    assert P.code_counts([2_000_000, 3]) == [(3, 1), (2_000_000, 1)]           # sparse big codes


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(min_value=-3, max_value=40000), max_size=200))
def test_code_counts_property(codes):
    out = P.code_counts(codes)
    assert sum(n for _, n in out) == len(codes)
    assert [c for c, _ in out] == sorted({max(c, -1) for c in codes})
    assert all(n > 0 for _, n in out)


def test_viewport_rgb_is_the_albedo(lib):
    for e in lib:
        rgb = P.viewport_rgb(e)
        assert len(rgb) == 3 and all(0.0 <= x <= 1.0 and np.isfinite(x) for x in rgb)
    # isotropic, no opposition, no roughness/specular: r_h = 1 - gamma H(mu0) exactly (notes §2)
    iso = _edited(lib.get(901), xi=0.0, b0=0.0, theta_bar_deg=0.0)
    iso.data["params"].pop("s", None)
    w = iso.params(P.preview_bandset()).w
    np.testing.assert_allclose(P.viewport_rgb(iso), r_h(np.asarray(w), P.VIEWPORT_MU0), atol=2e-4)

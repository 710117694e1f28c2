"""Class maps on the DEM grid, nearest-neighbour resampling, unknown codes, decimation, face codes."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters
from ssmc_addon.errors import SSMCInputError


def _dem(tmp_path, ny=8, nx=10, cell=10.0, hole=None):
    z = np.arange(ny * nx, dtype=np.float64).reshape(ny, nx)
    if hole is not None:
        z[hole] = np.nan
    p = tmp_path / "dem.tif"
    rasters.write_geotiff(p, z.astype(np.float32), x_ul=1000.0, y_ul=5000.0, sx=cell, sy=cell,
                    epsg=32616, nodata=-9999 if hole is not None else None)
    return D.read_dem(p)


def test_same_grid_classmap(tmp_path):
    dem = _dem(tmp_path)
    codes = (np.arange(80).reshape(8, 10) % 3 + 1).astype(np.uint16)
    p = tmp_path / "cm.tif"
    rasters.write_geotiff(p, codes, x_ul=1000.0, y_ul=5000.0, sx=10.0, sy=10.0, epsg=32616)
    cm = D.read_classmap(p, dem, known_codes={1, 2, 3})
    np.testing.assert_array_equal(cm.codes, codes)
    assert not cm.resampled and cm.counts() == {1: 27, 2: 27, 3: 26}
    # PNG and npz class maps of the same shape
    q = tmp_path / "cm.png"
    rasters.write_png(q, codes.astype(np.uint8))
    np.testing.assert_array_equal(D.read_classmap(q, dem, known_codes={1, 2, 3}).codes, codes)
    r = tmp_path / "cm.npz"
    np.savez(r, codes=codes)
    np.testing.assert_array_equal(D.read_classmap(r, dem, known_codes=None).codes, codes)


def test_nearest_neighbour_resampling(tmp_path):
    dem = _dem(tmp_path)              # 10 m cells, 8 x 10
    coarse = np.array([[1, 2], [3, 4]], np.uint8)   # 40 m x 50 m cells over the same extent
    p = tmp_path / "coarse.tif"
    rasters.write_geotiff(p, coarse, x_ul=1000.0, y_ul=5000.0, sx=50.0, sy=40.0, epsg=32616)
    cm = D.read_classmap(p, dem, known_codes={1, 2, 3, 4})
    assert cm.resampled
    expect = np.empty((8, 10), np.int32)
    expect[:4, :5], expect[:4, 5:], expect[4:, :5], expect[4:, 5:] = 1, 2, 3, 4
    np.testing.assert_array_equal(cm.codes, expect)


def test_wrong_shape_without_georef(tmp_path):
    dem = _dem(tmp_path)
    q = tmp_path / "small.png"
    rasters.write_png(q, np.ones((7, 10), np.uint8))
    with pytest.raises(SSMCInputError, match=r"shape \(7, 10\).*\(8, 10\)") as e:
        D.read_classmap(q, dem, known_codes=None)
    assert str(q) in str(e.value)


def test_classmap_not_covering_dem(tmp_path):
    dem = _dem(tmp_path)
    p = tmp_path / "part.tif"
    rasters.write_geotiff(p, np.ones((4, 10), np.uint8), x_ul=1000.0, y_ul=5000.0, sx=10.0, sy=10.0)
    with pytest.raises(SSMCInputError, match="40 class-map pixels are nodata"):
        D.read_classmap(p, dem, known_codes=None)


def test_unknown_codes_listed_with_counts(tmp_path):
    dem = _dem(tmp_path)
    codes = np.ones((8, 10), np.uint16)
    codes[0, :3] = 77
    codes[5, 5] = 900
    p = tmp_path / "cm.npz"
    np.savez(p, codes=codes)
    with pytest.raises(SSMCInputError) as e:
        D.read_classmap(p, dem, known_codes={1, 2})
    msg = str(e.value)
    assert str(p) in msg and "77 (3 px)" in msg and "900 (1 px)" in msg and "2 unknown" in msg


def test_classmap_nodata_where_dem_is_nodata_is_fine(tmp_path):
    dem = _dem(tmp_path, hole=(slice(0, 2), slice(0, 2)))
    codes = np.ones((8, 10), np.int16)
    codes[:2, :2] = -1
    p = tmp_path / "cm.npz"
    np.savez(p, codes=codes, nodata=-1)
    cm = D.read_classmap(p, dem, known_codes={1})
    assert not cm.valid[:2, :2].any()
    codes[3, 3] = -1
    np.savez(p, codes=codes, nodata=-1)
    with pytest.raises(SSMCInputError, match="1 class-map pixels are nodata"):
        D.read_classmap(p, dem, known_codes={1})


def test_fractional_and_negative_codes(tmp_path):
    dem = _dem(tmp_path)
    p = tmp_path / "f.npz"
    np.savez(p, codes=np.full((8, 10), 1.5))
    with pytest.raises(SSMCInputError, match="integers"):
        D.read_classmap(p, dem, known_codes=None)
    np.savez(p, codes=np.full((8, 10), -3))
    with pytest.raises(SSMCInputError, match="non-negative"):
        D.read_classmap(p, dem, known_codes=None)


def test_decimate_block_mean_and_mode(tmp_path):
    dem = _dem(tmp_path, ny=8, nx=10, cell=10.0)
    codes = np.ones((8, 10), np.int32)
    codes[:2, :2] = [[5, 5], [5, 1]]          # block (0, 0): three 5s and one 1 -> 5
    cm = D.ClassMap(codes=codes, valid=np.ones((8, 10), bool))
    d2, cm2, k = D.decimate(dem, 25.0, cm)
    assert k == (2, 2) and d2.shape == (4, 5) and d2.pixel_size_m == (20.0, 20.0)
    z = dem.elevation_m
    assert d2.elevation_m[0, 0] == pytest.approx(z[:2, :2].mean())
    X, Y = dem.xy()
    X2, Y2 = d2.xy()
    assert X2[0, 0] == pytest.approx(X[0, :2].mean()) and Y2[0, 0] == pytest.approx(Y[:2, 0].mean())
    assert cm2.codes[0, 0] == 5 and (cm2.codes.ravel()[1:] == 1).all()
    assert D.decimate(dem, 5.0, cm)[2] == (1, 1)         # finer than the data: unchanged
    with pytest.raises(SSMCInputError, match="target_gsd_m"):
        D.decimate(dem, -1.0)


def test_decimate_anisotropic_pixels(tmp_path):
    z = np.arange(12 * 20, dtype=np.float32).reshape(12, 20)
    p = tmp_path / "an.tif"
    rasters.write_geotiff(p, z, x_ul=0.0, y_ul=0.0, sx=1.0, sy=3.0)
    d2, _, k = D.decimate(D.read_dem(p), 6.5)
    assert k == (2, 6) and d2.shape == (6, 3) and d2.pixel_size_m == (6.0, 6.0)


def test_decimate_keeps_nodata_as_nan(tmp_path):
    dem = _dem(tmp_path, hole=(slice(0, 2), slice(0, 2)))
    d2, _, _ = D.decimate(dem, 20.0)
    assert np.isnan(d2.elevation_m[0, 0]) and np.isfinite(d2.elevation_m.ravel()[1:]).all()


def test_face_codes_majority():
    c = np.array([[1, 1, 2], [1, 3, 2]])
    # face 0: corners 1,1,1,3 -> 1; face 1: corners 1,2,3,2 -> 2
    np.testing.assert_array_equal(D.face_codes(c), [[1, 2]])
    # all different: the NW corner wins
    np.testing.assert_array_equal(D.face_codes(np.array([[4, 5], [6, 7]])), [[4]])


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10 ** 6), ny=st.integers(2, 9), nx=st.integers(2, 9),
       ncodes=st.integers(1, 4))
def test_face_codes_property(seed, ny, nx, ncodes):
    c = np.random.default_rng(seed).integers(0, ncodes, size=(ny, nx))
    f = D.face_codes(c)
    corners = np.stack([c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]])
    # the chosen code is one of the corners and no corner code is more frequent
    assert ((corners == f).any(axis=0)).all()
    nf = (corners == f).sum(axis=0)
    for k in range(4):
        assert (((corners == corners[k]).sum(axis=0)) <= nf).all()


def test_crop_to_valid(tmp_path):
    dem = _dem(tmp_path, hole=(slice(0, 2), slice(None)))      # two nodata rows on top
    cm = D.ClassMap(codes=np.arange(80, dtype=np.int32).reshape(8, 10), valid=np.ones((8, 10), bool))
    d2, cm2, box = D.crop_to_valid(dem, cm)
    assert box == (2, 8, 0, 10) and d2.shape == (6, 10) and np.isfinite(d2.elevation_m).all()
    np.testing.assert_array_equal(cm2.codes, cm.codes[2:])
    np.testing.assert_array_equal(d2.xy()[1], dem.xy()[1][2:])
    full = _dem(tmp_path)
    assert D.crop_to_valid(full)[0] is full

"""Issue #30: the tiled classify maps (core.scale.scaleclassify.write_channel_streamed) were written
as classic TIFF (bigtiff=False), so a map over 4 GiB failed when tifffile's 32-bit offsets ran out,
at the end of the run. They now take core.files.cog.write_tiff_streamed's BigTIFF choice.

Checked by a size computation, not a 4 GiB file: tifffile.TiffWriter is replaced by a recorder
that keeps the `bigtiff` it was opened with and stops the write at once (before any tile is
read), for a map whose size is derived here: a classic TIFF addresses its data with uint32
offsets, so it holds at most 2^32 bytes = 4 GiB; an int32 label map of 40,000 x 30,000 px is
4.8e9 bytes uncompressed (more than 4 GiB: a map of noisy labels need not compress), a float32
confidence map of the same size likewise; a 256 x 256 px map is 256 KiB."""
from __future__ import annotations

import numpy as np
import pytest

from ssmc_addon.core.scale import scaleclassify as SC


class _Stop(Exception):
    pass


@pytest.fixture
def opened(monkeypatch):
    import tifffile
    seen = []

    class Recorder:
        def __init__(self, path, bigtiff=False, **kw):
            seen.append(bool(bigtiff))
            raise _Stop

    monkeypatch.setattr(tifffile, "TiffWriter", Recorder)
    return seen


@pytest.mark.parametrize("dtype, nodata", [(np.int32, -1), (np.float32, "nan")])
def test_classify_map_over_4_gib_is_bigtiff(tmp_path, opened, dtype, nodata):
    H, W = 40_000, 30_000
    raw = H * W * np.dtype(dtype).itemsize
    assert raw > 2 ** 32                                     # over what uint32 offsets can address
    with pytest.raises(_Stop):
        SC.write_channel_streamed(tmp_path / "c.tif", (H, W), tmp_path, [[None]], [H], [W], "label.hapke",
                                  dtype=dtype, nodata=nodata, description="{}")
    assert opened == [True]
    assert not (tmp_path / "c.tif").exists()


def test_small_classify_map_stays_classic_tiff(tmp_path, opened):
    with pytest.raises(_Stop):
        SC.write_channel_streamed(tmp_path / "c.tif", (256, 256), tmp_path, [[None]], [256], [256], "label.hapke",
                                  dtype=np.int32, nodata=-1, description="{}")
    assert opened == [False]

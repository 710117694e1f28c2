"""Hardening round 6, item 7 (audit of readers): the render's library provenance hashed each
used entry's file with an unbounded `fh.read()` (after `os.path.isfile`): an entry file replaced
since it was loaded by a huge file was read whole, and one replaced by a FIFO lost its hash
silently. It now reads the file as the library does (`read_bytes_bounded`, library.MAX_FILE_BYTES)."""
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import pytest

from ssmc_addon.core.files.paths import LIBRARY_DIR
from ssmc_addon.core.materials.library import MAX_FILE_BYTES
from ssmc_addon.core.render.renderplan import library_provenance
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core


@dataclass
class _Entry:                 # the attributes library_provenance reads of a library.Entry
    source_file: object
    name: str = "x"
    klass: str = "soil"
    layer: str = "user"


def test_hard6_provenance_hashes_a_regular_entry_file():
    f = Path(LIBRARY_DIR) / "00004_garden_dirt.toml"
    rec = library_provenance({4: _Entry(f)})
    assert rec["4"]["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert library_provenance({5: _Entry(None)})["5"]["sha256"] is None


def test_hard6_provenance_refuses_an_entry_file_beyond_the_library_bound(tmp_path):
    big = tmp_path / "e.toml"
    with open(big, "wb") as fh:                     # sparse: no disk used
        fh.truncate(MAX_FILE_BYTES + 1)
    with pytest.raises(SSMCInputError) as exc:      # main: read whole and hashed
        library_provenance({7: _Entry(big)})
    assert str(big) in str(exc.value)


def test_hard6_provenance_refuses_a_fifo_in_place_of_the_entry_file(tmp_path):
    fifo = tmp_path / "e.toml"
    os.mkfifo(fifo)
    with pytest.raises(SSMCInputError) as exc:      # main: no hash, said nowhere
        library_provenance({7: _Entry(fifo)})
    assert str(fifo) in str(exc.value) and "FIFO" in str(exc.value)

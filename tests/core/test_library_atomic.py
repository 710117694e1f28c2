"""core.files.atomic: a failed or killed write never damages the previous file."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ssmc_addon.core.files import atomic
from ssmc_addon.core.files.atomic import (atomic_dir_publish, atomic_path, atomic_write_bytes,
                                          atomic_write_json, atomic_write_text, cleanup_stale_temps)

ROOT = Path(__file__).resolve().parents[2]


def _leftovers(d: Path):
    return sorted(p.name for p in d.iterdir() if p.name.startswith("."))


def test_write_and_replace(tmp_path):
    p = tmp_path / "a.toml"
    atomic_write_text(p, "one\n")
    assert p.read_text() == "one\n"
    atomic_write_text(p, "two\r\n")
    assert p.read_bytes() == b"two\r\n"  # newlines written as given
    atomic_write_json(tmp_path / "b.json", {"x": 1})
    assert (tmp_path / "b.json").read_text() == '{\n  "x": 1\n}\n'
    assert _leftovers(tmp_path) == []


def test_new_file_mode_follows_umask_and_existing_mode_kept(tmp_path):
    p = tmp_path / "m.txt"
    atomic_write_bytes(p, b"x")
    mask = os.umask(0o022); os.umask(mask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~mask)
    os.chmod(p, 0o640)
    atomic_write_bytes(p, b"y")
    assert (p.stat().st_mode & 0o777) == 0o640


def test_replace_failure_leaves_previous_intact(tmp_path, monkeypatch):
    p = tmp_path / "lib.toml"
    atomic_write_text(p, "old")

    def boom(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(OSError, match="disk on fire"):
        atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_write_failure_midway_leaves_previous_intact(tmp_path, monkeypatch):
    p = tmp_path / "lib.toml"
    atomic_write_text(p, "old")

    def bad_fsync(fd):
        raise OSError("I/O error")

    monkeypatch.setattr(atomic.os, "fsync", bad_fsync)
    with pytest.raises(OSError):
        atomic_write_text(p, "new" * 1000)
    assert p.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_path_publish_and_abort(tmp_path):
    p = tmp_path / "img.png"
    with atomic_path(p) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png"
        tmp.write_bytes(b"png1")
    assert p.read_bytes() == b"png1"
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("writer crashed")
    assert p.read_bytes() == b"png1"
    assert _leftovers(tmp_path) == []


def test_refuses_directory_target_and_missing_parent(tmp_path):
    with pytest.raises(IsADirectoryError):
        atomic_write_text(tmp_path, "x")
    with pytest.raises(FileNotFoundError):
        atomic_write_text(tmp_path / "nope" / "f.txt", "x")


def test_dir_publish_new_replace_and_abort(tmp_path):
    out = tmp_path / "render"
    with atomic_dir_publish(out) as d:
        (d / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1"
    with atomic_dir_publish(out) as d:
        (d / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    with pytest.raises(ValueError):
        with atomic_dir_publish(out) as d:
            (d / "c.txt").write_text("3")
            raise ValueError("abort")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    assert _leftovers(tmp_path) == []


def test_cleanup_stale_temps(tmp_path):
    # only a temporary with this program's owner tag whose owner is dead goes; an untagged one of
    # any age (it may be the user's) stays (issue 25 item 1)
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    stale = tmp_path / f".x.toml.{atomic.owner_tag(p.pid)}abc.tmp.toml"
    stale.write_text("half")
    untagged = tmp_path / ".x.toml.abc.tmp.toml"
    untagged.write_text("half")
    keep = tmp_path / "x.toml"
    keep.write_text("ok")
    old = time.time() - 7200
    os.utime(untagged, (old, old))
    removed = cleanup_stale_temps(tmp_path)
    assert removed == [stale] and keep.exists() and untagged.read_text() == "half"


_KILL_CHILD = r"""
import sys, os
sys.path.insert(0, sys.argv[1])
from ssmc_addon.core.files.atomic import atomic_write_bytes
path = sys.argv[2]
big = b"N" * (16 << 20)        # 16 MiB: the write takes long enough to be killed in the middle
print("ready", flush=True)
while True:
    atomic_write_bytes(path, big)
"""


def test_kill_mid_write_leaves_previous_intact(tmp_path):
    """SIGKILL a process repeatedly rewriting a file at random moments: the file is always either
    the complete old content or the complete new content, never a prefix or a mixture."""
    p = tmp_path / "lib.bin"
    old = b"O" * 1000
    atomic_write_bytes(p, old)
    for delay in (0.0, 0.05, 0.15, 0.3):
        child = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(ROOT), str(p)],
                                 stdout=subprocess.PIPE)
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.wait()
        data = p.read_bytes()
        assert data == old or (len(data) == 16 << 20 and data.count(b"N") == len(data))
        visible = [q for q in tmp_path.iterdir() if not q.name.startswith(".")]
        assert visible == [p]
        for q in tmp_path.iterdir():  # stray temps may exist after SIGKILL: never the target
            if q != p:
                q.unlink()

"""Atomic file writes: a reader (or a crash) sees either the old file or the new one, never half.

Every writer in the extension uses these helpers (project rule: "Writes are atomic (temp file in the
same dir + os.replace)"). The recipe, for each helper:

1. create a temporary file *in the destination directory* (same filesystem, so the rename is atomic;
   the name starts with a dot and contains ``.tmp`` so globbing for ``*.toml`` never picks it up);
2. write everything, ``flush`` and ``os.fsync`` the file;
3. ``os.replace(tmp, path)`` (atomic on POSIX and on Windows for files on one volume);
4. ``fsync`` the directory (POSIX) so the rename itself survives a power cut.

If anything fails before step 3 the temporary file is removed and the destination is untouched; the
exception propagates. A process killed with SIGKILL mid-write can leave a stray ``.<name>.*.tmp*``
file behind but never a damaged destination; `cleanup_stale_temps` removes such leftovers.

API
- ``atomic_write_bytes(path, data, *, mode=None) -> Path``
- ``atomic_write_text(path, text, *, encoding="utf-8", mode=None) -> Path`` (newlines written as is)
- ``atomic_write_json(path, obj, *, indent=2, mode=None) -> Path`` (UTF-8, sorted keys off, trailing newline)
- ``atomic_path(path, *, mode=None)`` context manager yielding a temporary *path* with the same
  suffix as ``path`` (for writers that need a filename: OpenEXR, tifffile, PIL, matplotlib);
  on a clean exit the file is published with ``os.replace``; on an exception it is deleted.
- ``atomic_dir_publish(path)`` context manager yielding a temporary *directory* next to ``path``;
  on a clean exit it replaces ``path`` (see its docstring for the exact guarantee).
- ``cleanup_stale_temps(directory, older_than_s=3600) -> list[Path]``.

``mode`` is the permission bits of a new file; by default an existing destination keeps its mode and
a new one gets ``0o666 & ~umask`` (what ``open(path, "w")`` would give), not mkstemp's 0o600.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import stat
import tempfile
import time
from pathlib import Path
from typing import Iterator

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_path",
    "atomic_dir_publish",
    "cleanup_stale_temps",
    "TEMP_MARK",
]

TEMP_MARK = ".tmp"  # every temporary name is ".<dest name>.<random>.tmp<suffix>"


def _umask() -> int:
    # os.umask can only be read by setting it; restore at once (single-threaded use is fine here).
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _target_mode(path: Path, mode: int | None) -> int:
    if mode is not None:
        return mode
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return 0o666 & ~_umask()


def _fsync_dir(directory: Path) -> None:
    """fsync a directory so a rename inside it is durable (POSIX only; a no-op elsewhere)."""
    if os.name != "posix":
        return
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _prepare(path) -> Path:
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, refusing to replace it with a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"{parent}: directory does not exist (cannot write {path.name})")
    return path


def _mkstemp(path: Path) -> tuple[int, Path]:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_MARK + path.suffix,
                               dir=path.parent if str(path.parent) else ".")
    return fd, Path(tmp)


def _unlink_quiet(p: Path) -> None:
    try:
        os.unlink(p)
    except FileNotFoundError:
        pass


def _publish(tmp: Path, path: Path, perm: int) -> None:
    """The last step of every file write: permissions, atomic rename, durable directory entry."""
    os.chmod(tmp, perm)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def atomic_write_bytes(path, data: bytes, *, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same directory, fsync, os.replace)."""
    path = _prepare(path)
    perm = _target_mode(path, mode)
    fd, tmp = _mkstemp(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        _publish(tmp, path, perm)
    except BaseException:
        _unlink_quiet(tmp)
        raise
    return path


def atomic_write_text(path, text: str, *, encoding: str = "utf-8", mode: int | None = None) -> Path:
    """Write ``text`` atomically; newlines are written exactly as given (no platform translation)."""
    return atomic_write_bytes(path, text.encode(encoding), mode=mode)


def atomic_write_json(path, obj, *, indent: int = 2, mode: int | None = None) -> Path:
    """Serialise ``obj`` to JSON (UTF-8, NaN/Inf refused) and write it atomically with a final newline."""
    text = json.dumps(obj, indent=indent, ensure_ascii=False, allow_nan=False) + "\n"
    return atomic_write_text(path, text, mode=mode)


@contextlib.contextmanager
def atomic_path(path, *, mode: int | None = None) -> Iterator[Path]:
    """Yield a temporary path (same directory, same suffix) to write to; publish it on success.

    >>> with atomic_path("out/render.exr") as tmp:   # doctest: +SKIP
    ...     write_exr(tmp, pixels)                    # a library that wants a filename

    The temporary file exists (empty) when the block starts; the writer may overwrite or recreate it.
    On a clean exit the file is fsynced and ``os.replace``d onto ``path``; if the block raises, or
    the writer did not produce the file, the temporary is removed and ``path`` is left untouched.
    """
    path = _prepare(path)
    perm = _target_mode(path, mode)
    fd, tmp = _mkstemp(path)
    os.close(fd)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"{path}: the writer did not create the temporary file {tmp.name}")
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        _publish(tmp, path, perm)
    except BaseException:
        _unlink_quiet(tmp)
        raise


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirnames, filenames in os.walk(root):
        for name in filenames:
            p = Path(dirpath) / name
            if p.is_symlink():
                continue
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
        _fsync_dir(Path(dirpath))


@contextlib.contextmanager
def atomic_dir_publish(path) -> Iterator[Path]:
    """Yield a temporary directory next to ``path``; on a clean exit it becomes ``path``.

    For a multi-file output (e.g. a render folder: EXR + render.json + preview) that must appear
    complete or not at all. If the block raises, the temporary directory is deleted and ``path`` is
    untouched.

    Guarantee: if ``path`` does not exist, publishing is one atomic ``os.rename``. If it exists, the
    old directory is first renamed aside to ``.<name>.<random>.old``, the new one renamed into place,
    then the old one deleted. A crash between those two renames (a window of one system call) leaves
    no ``path`` but the complete old directory under the ``.old`` name -- never a mixed or half-written
    one. (POSIX has no portable atomic directory exchange.)
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"{parent}: directory does not exist (cannot publish {path.name})")
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{path}: exists and is not a directory")
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=TEMP_MARK, dir=parent))
    try:
        yield tmpdir
        os.chmod(tmpdir, 0o777 & ~_umask())
        _fsync_tree(tmpdir)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=parent))
            os.rmdir(old)  # reserve a unique name, then rename onto it
            os.rename(path, old)
            try:
                os.rename(tmpdir, path)
            except BaseException:
                os.rename(old, path)  # put the previous directory back
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmpdir, path)
    except BaseException:
        shutil.rmtree(tmpdir, ignore_errors=True)
        raise
    _fsync_dir(parent)


def cleanup_stale_temps(directory, older_than_s: float = 3600.0) -> list[Path]:
    """Remove temporary files/dirs left by killed writers (``.*.tmp*`` / ``.*.old``) older than
    ``older_than_s`` seconds in ``directory`` (not recursive). Returns what was removed."""
    directory = Path(directory)
    removed: list[Path] = []
    if not directory.is_dir():
        return removed
    now = time.time()
    for p in directory.iterdir():
        name = p.name
        if not name.startswith("."):
            continue
        if TEMP_MARK not in name and not name.endswith(".old"):
            continue
        try:
            if now - p.lstat().st_mtime < older_than_s:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except FileNotFoundError:
            continue
    return removed

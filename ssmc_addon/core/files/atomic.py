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
file behind but never a damaged destination; `cleanup_stale_temps` removes such leftovers (only
names with this program's owner tag whose owner is dead: never a name the user made).

API
- ``atomic_write_bytes(path, data, *, mode=None) -> Path``
- ``atomic_write_text(path, text, *, encoding="utf-8", mode=None) -> Path`` (newlines written as is)
- ``atomic_write_json(path, obj, *, indent=2, mode=None) -> Path`` (UTF-8, sorted keys off, trailing newline)
- ``atomic_path(path, *, mode=None)`` context manager yielding a temporary *path* with the same
  suffix as ``path`` (for writers that need a filename: OpenEXR, tifffile, PIL, matplotlib);
  on a clean exit the file is published with ``os.replace``; on an exception it is deleted.
- ``atomic_dir_publish(path)`` context manager yielding a temporary *directory* next to ``path``;
  on a clean exit it replaces ``path`` (see its docstring for the exact guarantee).
- ``cleanup_stale_temps(directory, older_than_s=3600, *, prefix=".") -> list[Path]``.
- ``check_plain_name(name, *, suffix=None) -> str | None``: why ``name`` is not a plain file name.
- ``check_output_dir(out, *, field="--out")`` / ``check_output_file(path, *, field)``: an output
  folder / file that can be written (no file or dangling link on its way), checked before any work.
- ``check_distinct_files(inputs, outputs)``: no output of a command is an input or another output.
- ``dir_lock(directory, ...)``: exclusive lock file (pid, host, start time; O_EXCL; stale ones of
  dead processes taken over).
- ``output_run(out_dir, ...) -> OutputRun``: lock + recovery + private run folder for a multi-file
  output set; ``OutputRun.publish(names)`` publishes the set (journalled, rolled back if it dies);
  ``recover_output_dir(out_dir)`` does a run's recovery step alone.
- ``check_outputs_ours(out_dir, names)`` / ``foreign_outputs(out_dir, names)``: a name already in
  ``out_dir`` is replaced only when an earlier output set of ours there lists it (its last-published
  JSON record's "files"); ``publish`` checks it too, so no writer replaces a file it did not make.
- ``private_tempdir(prefix, ...)``: a private temporary folder removed on every exit path;
  ``cleanup_system_temps()`` removes what dead processes left of them in the system temp folder.
- ``signals_as_exceptions()``: SIGTERM/SIGHUP raise ``Interrupted`` so cleanup runs.

Temporary names carry their owner: ``.<dest name>.~<pid>-<host>~<random>.tmp<suffix>`` (``host`` is
6 hex digits of the host name's SHA-1), so a later run decides exactly whether the writer is dead
(same host and that pid is not running) instead of guessing by age; names without that tag (or
from another host) are never removed, whatever their age.

``mode`` is the permission bits of a new file; by default an existing destination keeps its mode and
a new one gets ``0o666 & ~umask`` (what ``open(path, "w")`` would give), not mkstemp's 0o600.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import stat
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from ...errors import SSMCInputError

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_path",
    "atomic_dir_publish",
    "cleanup_stale_temps",
    "check_plain_name",
    "check_output_dir",
    "check_output_file",
    "check_distinct_files",
    "dir_lock",
    "output_run",
    "OutputRun",
    "recover_output_dir",
    "private_tempdir",
    "cleanup_system_temps",
    "signals_as_exceptions",
    "Interrupted",
    "pid_alive",
    "owner_tag",
    "TEMP_MARK",
    "LOCK_NAME",
    "check_outputs_ours",
    "foreign_outputs",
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
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{owner_tag()}", suffix=TEMP_MARK + path.suffix,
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
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.{owner_tag()}", suffix=TEMP_MARK, dir=parent))
    try:
        yield tmpdir
        os.chmod(tmpdir, 0o777 & ~_umask())
        _fsync_tree(tmpdir)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.{owner_tag()}", suffix=".old", dir=parent))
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


# --- owners of temporary names --------------------------------------------------------------------

# The whole shape of a temporary name this program makes (mkstemp/mkdtemp add 8 random characters
# from [a-z0-9_]; a tile attempt none): ``<prefix...>~<pid>-<host>~<random>.tmp[<suffix>]`` or
# ``...~<random>.old``. Only such names are ever removed by `cleanup_stale_temps` (a user's
# ``.env.tmpl`` or ``.bashrc.old`` never matches).
_TEMP_NAME_RE = re.compile(r"~(\d+)-([0-9a-f]{6})~[a-z0-9_]*(?:\.tmp(?:\.[^.~/\\]+)?|\.old)\Z")


def _host_tag() -> str:
    return hashlib.sha1(socket.gethostname().encode("utf-8", "replace")).hexdigest()[:6]


def owner_tag(pid: int | None = None) -> str:
    """``~<pid>-<host>~``: the owner mark every temporary name of this module carries."""
    return f"~{os.getpid() if pid is None else int(pid)}-{_host_tag()}~"


def pid_alive(pid: int) -> bool:
    """True if a process with this id runs on this machine (a zombie counts as running)."""
    if pid <= 0:
        return False
    if os.name == "nt":  # os.kill(pid, 0) would terminate the process on Windows
        import ctypes
        k32 = ctypes.WinDLL("kernel32", use_last_error=True)
        h = k32.OpenProcess(0x1000, False, int(pid))   # PROCESS_QUERY_LIMITED_INFORMATION
        if not h:
            return ctypes.get_last_error() == 5            # access denied: it exists
        try:
            code = ctypes.c_ulong()
            return bool(k32.GetExitCodeProcess(h, ctypes.byref(code))) and code.value == 259  # STILL_ACTIVE
        finally:
            k32.CloseHandle(h)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _proc_start(pid: int) -> str | None:
    """Start time of `pid` in clock ticks since boot (Linux /proc; None elsewhere): tells a reused
    pid from the process that wrote a lock."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as fh:
            return fh.read().rsplit(b")", 1)[1].split()[19].decode()
    except (OSError, IndexError):
        return None


def _owner_state(name: str) -> str:
    """'dead', 'alive', 'foreign' (another host: cannot tell) or 'untagged' for a name: 'untagged'
    unless the whole name has the shape of this module's temporaries (`_TEMP_NAME_RE`)."""
    m = _TEMP_NAME_RE.search(name)
    if m is None:
        return "untagged"
    if m.group(2) != _host_tag():
        return "foreign"
    return "alive" if pid_alive(int(m.group(1))) else "dead"


def _rm(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    else:
        p.unlink()


def _warn(text: str) -> None:
    print(f"ssmc_addon: warning: {text}", file=sys.stderr)


def cleanup_stale_temps(directory, older_than_s: float = 3600.0, *, prefix: str = ".") -> list[Path]:
    """Remove the temporaries killed writers of this program left in ``directory`` (not
    recursive): names starting with ``prefix`` that have the whole shape of this module's
    temporary names, ``<prefix...>~<pid>-<host>~<random>.tmp[<suffix>]`` or ``....old``, whose
    owner is dead (this host, pid not running). Nothing else is ever removed, whatever its age: a
    live owner's, another host's (cannot tell) and every name without that owner tag (the user's
    ``.env.tmpl``, ``.bashrc.old``, a folder ``.config.old``; temporaries of versions before the
    tag) are kept. A run folder (`output_run`) whose publication was cut short is left for
    `OutputRun` recovery, which needs the output folder's lock. A dead owner's temporary that cannot
    be removed (another user's, in the shared system temporary folder) is skipped with a warning on
    stderr. Returns what was removed. (``older_than_s`` is kept for callers; it no longer decides
    anything: age never makes a name ours.)"""
    directory = Path(directory)
    removed: list[Path] = []
    if not directory.is_dir():
        return removed
    try:
        listing = list(directory.iterdir())
    except OSError as exc:
        _warn(f"cannot list {directory} to remove dead processes' temporaries ({exc.strerror or exc}); skipped")
        return removed
    for p in listing:
        name = p.name
        if not name.startswith(prefix) or _owner_state(name) != "dead":
            continue
        try:
            if name.startswith(_RUN_PREFIX) and (p / _JOURNAL).exists():
                continue   # a publication to roll back: only under the folder's lock
            _rm(p)
            removed.append(p)
        except FileNotFoundError:
            continue
        except OSError as exc:   # e.g. another user's, in /tmp: not ours to force
            _warn(f"cannot remove {p}, a temporary left by a dead process ({type(exc).__name__}: "
                  f"{exc.strerror or exc}); skipped")
    return removed


# --- inputs and outputs of one command are distinct files ---------------------------------------

def _file_key(path) -> tuple:
    """What identifies the file ``path`` names: (device, inode) when it exists (symbolic and hard
    links to one file agree), else its absolute path with symbolic links resolved."""
    try:
        st = os.stat(path)
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", os.path.normcase(str(Path(path).expanduser().resolve())))


def check_distinct_files(inputs, outputs) -> None:
    """Refuse a command whose outputs collide: ``inputs`` and ``outputs`` are (label, path)
    pairs (label: the option or argument that names it, e.g. "--report", "MEASUREMENTS"; a None
    path is skipped). An output that is the same file as an input (it would replace what was
    read) or as another output (one would replace the other) raises `SSMCInputError` naming both
    labels and the file. Same file = same (device, inode) for files that exist (symbolic and hard
    links included), same resolved path otherwise. Call it before any work or write."""
    inputs, seen = list(inputs), {}
    for label, p in inputs:
        if p is not None:
            seen.setdefault(_file_key(p), label)
    for label, p in outputs:
        if p is None:
            continue
        key = _file_key(p)
        if key in seen:
            other = seen[key]
            what = "an input it reads" if any(other == lb for lb, _ in inputs) else "another output"
            raise SSMCInputError(f"names the same file as {other} ({what}); an output never replaces "
                                 f"an input or another output: give {label} another file",
                                 file=p, field=label)
        seen[key] = label


# --- plain output names -----------------------------------------------------------------------------

_WIN_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}
_BAD_CHARS = set('/\\:<>"|?*')
MAX_NAME_BYTES = 200   # leaves room for the temporary affix within the usual 255-byte limit


def check_plain_name(name, *, suffix: str | None = None) -> str | None:
    """Why ``name`` is not a plain file name for an output (None when it is): a non-empty string
    without a path separator or drive (``/``, ``\\``, ``:``), no ``.``/``..``, not hidden (no
    leading dot: those are this module's temporaries), no control or NUL character, none of
    ``<>"|?*``, no leading/trailing space, not a Windows device name (CON, NUL, COM1...), at most
    200 UTF-8 bytes, ending in ``suffix`` (case-insensitive) when given."""
    if not isinstance(name, str):
        return f"expected a file name string, got {type(name).__name__}"
    if name == "":
        return "is empty: expected a plain file name"
    shown = ascii(name)
    if name in (".", ".."):
        return f"{shown} is a directory, not a file name"
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return f"{shown} contains a control character"
    bad = sorted(set(name) & _BAD_CHARS)
    if bad:
        return (f"{shown} is not a plain file name (contains {' '.join(bad)}): output names are file "
                f"names inside the output folder, never paths")
    if name.startswith("."):
        return f"{shown} starts with a dot (hidden names are reserved for temporary files)"
    if name != name.strip() or name.endswith("."):
        return f"{shown} starts or ends with a space or ends with a dot"
    if name.split(".")[0].lower() in _WIN_RESERVED:
        return f"{shown} is a reserved device name on Windows"
    if len(name.encode("utf-8")) > MAX_NAME_BYTES:
        return f"{shown} is longer than {MAX_NAME_BYTES} bytes"
    if suffix is not None and (not name.lower().endswith(suffix.lower()) or len(name) <= len(suffix)):
        return f"{shown} must end in {suffix}"
    return None


# --- output paths checked before any work -----------------------------------------------------------

def _nearest_existing(p: Path) -> Path:
    """The nearest of ``p``'s ancestors (lexically, ``p`` absolute) that exists as a name (a dangling
    symbolic link counts: it is there, pointing nowhere)."""
    for a in p.parents:
        if os.path.lexists(a):
            return a
    return Path(p.anchor)


def _why_not_a_folder(a: Path) -> str | None:
    if a.is_symlink() and not a.exists():
        return f"{a} is a symbolic link to {os.readlink(a)!r}, which does not exist"
    if not a.is_dir():
        return f"{a} exists and is not a folder"
    if not os.access(a, os.W_OK | os.X_OK):
        return f"folder {a} is not writable"
    return None


def check_output_dir(out, *, field: str = "--out") -> Path:
    """An output folder checked before any work is done (every command with a folder ``--out``
    calls this first): ``out`` is an existing writable folder, or a name that can be created:
    not a dangling symbolic link, no existing file or dangling link among its ancestors (``a/b``
    below the file ``a``), the nearest existing ancestor a writable folder. Raises SSMCInputError
    naming ``out`` and ``field``; creates nothing. Returns ``Path(out)``."""
    out = Path(out)
    if out.is_symlink() and not out.exists():
        raise SSMCInputError(f"is a symbolic link to {os.readlink(out)!r}, which does not exist; give an "
                             "existing folder or a new name", file=out, field=field)
    if os.path.lexists(out):
        why = _why_not_a_folder(out)
        if why:
            raise SSMCInputError("exists and is not a directory" if not out.is_dir() else why,
                                 file=out, field=field)
        return out
    why = _why_not_a_folder(_nearest_existing(out.absolute()))
    if why:
        raise SSMCInputError(f"cannot create the output folder: {why}", file=out, field=field)
    return out


def check_output_file(path, *, field: str) -> Path:
    """An output file checked before any work is done: its folder exists and is a writable folder
    (not a file, not a dangling symbolic link), and ``path`` itself is not a folder, a dangling
    symbolic link or anything but a regular file where it exists. Raises SSMCInputError naming
    ``path`` and ``field``; creates nothing. Returns ``Path(path)``."""
    p = Path(path)
    if p.is_symlink() and not p.exists():
        raise SSMCInputError(f"is a symbolic link to {os.readlink(p)!r}, which does not exist", file=p,
                             field=field)
    if p.exists() and not p.is_file():
        from .textread import file_kind
        raise SSMCInputError(f"exists and is a {file_kind(p.stat().st_mode)}, not a regular file",
                             file=p, field=field)
    parent = p.absolute().parent
    if not os.path.lexists(parent):
        raise SSMCInputError(f"folder {parent} does not exist", file=p, field=field)
    why = _why_not_a_folder(parent)
    if why:
        raise SSMCInputError(why, file=p, field=field)
    return p


# --- signals ----------------------------------------------------------------------------------------

class Interrupted(KeyboardInterrupt):
    """SIGTERM/SIGHUP turned into an exception (like SIGINT's KeyboardInterrupt) so that every
    ``finally`` runs; ``signum`` is the signal (the command line exits 128 + signum)."""

    def __init__(self, signum: int):
        super().__init__(f"signal {signum}")
        self.signum = signum


@contextlib.contextmanager
def signals_as_exceptions():
    """While the block runs, SIGTERM and SIGHUP raise `Interrupted` (SIGINT raises
    KeyboardInterrupt as usual). Only in the main thread and only over the default handlers (a
    handler someone else installed, e.g. Blender's, is left alone); restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {}

    def handler(signum, _frame):
        raise Interrupted(signum)

    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            saved[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)


# --- private temporary folders -------------------------------------------------------------------

@contextlib.contextmanager
def private_tempdir(prefix: str = "ssmc_", dir=None, *, as_default: bool = False) -> Iterator[Path]:
    """A new folder ``<prefix>~<pid>-<host>~<random>.tmp`` in ``dir`` (default: the system
    temporary folder), removed with everything in it on every exit path. Stale folders of this
    prefix left by dead processes are removed first. ``as_default``: `tempfile` creates its files in
    it while the block runs (for code we do not own that writes to ``tempfile.gettempdir()``, e.g.
    Cycles' OSL compile helper); the previous default is restored afterwards."""
    base = Path(dir) if dir is not None else Path(tempfile.gettempdir())
    cleanup_stale_temps(base, prefix=prefix)
    d = Path(tempfile.mkdtemp(prefix=f"{prefix}{owner_tag()}", suffix=TEMP_MARK, dir=base))
    saved = tempfile.tempdir
    if as_default:
        tempfile.tempdir = str(d)
    try:
        yield d
    finally:
        if as_default:
            tempfile.tempdir = saved
        shutil.rmtree(d, ignore_errors=True)


SYSTEM_TEMP_PREFIXES = ("ssmc_cli_", "ssmc_render_", "ssmc_osl_", "ssmc_shader_")


def cleanup_system_temps(prefixes=SYSTEM_TEMP_PREFIXES, older_than_s: float = 3600.0) -> list[Path]:
    """Remove this extension's folders that dead processes left in the system temporary folder:
    `private_tempdir` folders of those prefixes whose owner is dead (`cleanup_stale_temps`: one
    that cannot be removed, another user's, is skipped with a warning). Untagged names are never
    removed (the empty ``ssmc_render_*`` folders versions before the owner tag leaked stay: they
    cannot be told from someone else's). Returns what was removed."""
    base = Path(tempfile.gettempdir())
    removed: list[Path] = []
    for prefix in prefixes:
        removed += cleanup_stale_temps(base, older_than_s, prefix=prefix)
    return removed


# --- exclusive lock on an output folder -------------------------------------------------------------

LOCK_NAME = ".ssmc.lock"
_STALE_EMPTY_S = 10.0   # an empty/unreadable lock older than this was left by a crash between create and
                        # write (versions before the lock was written in full before it got its name)


_MAX_LOCK_BYTES = 64 << 10   # a lock this program writes is ~300 bytes


def _read_lock(path: Path, *, field: str = "--out"):
    """The owner document of a lock file; None when there is none; {} when it is empty or damaged.
    A lock name that is not a regular file of at most 64 KiB (a FIFO, /dev/zero, a folder, ...) was
    not made by this program: SSMCInputError naming it (it is never read, waited on or removed)."""
    from .textread import read_bytes_bounded
    if not os.path.lexists(path):
        return None
    try:
        raw = read_bytes_bounded(path, max_bytes=_MAX_LOCK_BYTES, field=field, what="lock file")
    except SSMCInputError as exc:
        if not os.path.lexists(path):
            return None                   # released meanwhile
        raise SSMCInputError(f"{exc.message}; this is not a lock this program wrote: remove {path} "
                             f"yourself if it is not needed", file=path.parent, field=field) from None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _owner_alive(owner: dict) -> bool:
    if owner.get("host") != socket.gethostname():
        return True                       # another machine: cannot tell, assume it runs
    pid = owner.get("pid")
    if not isinstance(pid, int) or not pid_alive(pid):
        return False
    rec, now = owner.get("proc_start"), _proc_start(pid)
    return not (rec is not None and now is not None and rec != now)   # a reused pid is not the owner


def _create_exclusive(path: Path, doc: dict) -> bool:
    """Create the lock ``path`` holding ``doc`` if no file of that name exists (False otherwise).
    The document is written in full into an owner-tagged temporary first, and only then given the
    lock's name with ``os.link`` (which fails if the name exists: as exclusive as O_EXCL), so the
    lock is never seen empty or half-written; a process killed before the link leaves only the
    temporary, which the next run's cleanup removes (its owner is dead). Where hard links are not
    supported, O_CREAT|O_EXCL and a write (the empty window of one write; see `_is_stale`)."""
    if os.path.lexists(path):
        return False                       # taken (or something else there): no temporary needed
    text = (json.dumps(doc) + "\n").encode("utf-8")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{owner_tag()}", suffix=TEMP_MARK, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError:                    # no hard links on this filesystem
            try:
                lfd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(lfd, "wb") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        _fsync_dir(path.parent)
        return True
    finally:
        _unlink_quiet(Path(tmp))


def _is_stale(path: Path, owner) -> bool:
    if owner == {}:   # empty or damaged
        try:
            return time.time() - path.stat().st_mtime > _STALE_EMPTY_S
        except FileNotFoundError:
            return False
    return owner is not None and not _owner_alive(owner)


def _lock_doc(what: str) -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "proc_start": _proc_start(os.getpid()),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "started": time.time(),
            "what": what, "argv": sys.argv[:8]}


def _take_over(lock: Path, owner: dict, me: dict) -> None:
    """Remove a stale lock, serialised by a short-lived breaker lock so that two processes that
    both found it stale cannot remove each other's fresh lock."""
    breaker = lock.with_name(lock.name + ".break")
    for _ in range(200):
        if _create_exclusive(breaker, me):
            try:
                if _read_lock(lock) == owner:      # still the same stale owner
                    _unlink_quiet(lock)
            finally:
                _unlink_quiet(breaker)
            return
        b = _read_lock(breaker)
        if b is not None and _is_stale(breaker, b):
            _unlink_quiet(breaker)
        else:
            time.sleep(0.01)


@contextlib.contextmanager
def dir_lock(directory, *, what: str = "render", lock_name: str = LOCK_NAME, field: str = "--out"):
    """Hold an exclusive lock on ``directory`` (which must exist) while the block runs.

    The lock is the file ``directory/lock_name`` holding JSON ``{pid, host, proc_start,
    started_utc, started, what, argv}``, written in full under a temporary name and then linked to
    the lock's name (exclusive like O_CREAT|O_EXCL; `_create_exclusive`), so a kill can never leave
    it empty. A lock name that is not a regular file (a FIFO, a link to /dev/zero) is refused with
    `SSMCInputError`, never read or removed. A lock whose owner is dead (same
    host, pid not running, or the pid now belongs to a process started later) is taken over. A
    live owner (or one on another host, which cannot be checked) makes this raise
    `SSMCInputError` (exit 2) naming the folder, the owner's pid, host and start time. Released
    (the file removed, if it is still ours) on every exit path."""
    directory = Path(directory)
    lock = directory / lock_name
    me = _lock_doc(what)
    for _ in range(100):
        if _create_exclusive(lock, me):
            break
        owner = _read_lock(lock, field=field)
        if owner is None:
            continue                      # released meanwhile
        if _is_stale(lock, owner):
            _take_over(lock, owner, me)
            continue
        if owner == {}:                   # being written right now
            time.sleep(0.05)
            continue
        raise SSMCInputError(
            f"another {owner.get('what', 'writer')} is writing to this folder (pid {owner.get('pid')} on "
            f"{owner.get('host')}, started {owner.get('started_utc')}); wait for it to finish, or "
            f"remove {lock} if that process is gone", file=directory, field=field)
    else:
        raise SSMCInputError(f"could not take the lock {lock}", file=directory, field=field)
    try:
        yield lock
    finally:
        try:
            if _read_lock(lock, field=field) == me:
                _unlink_quiet(lock)
        except SSMCInputError:
            pass                          # replaced by something else meanwhile: not ours to remove


# --- one run writing a set of files into an output folder ---------------------------------------

_RUN_PREFIX = ".ssmc-run."
_JOURNAL = "publish.json"


@dataclass
class OutputRun:
    """A run that holds ``out_dir``'s lock: ``dir`` is its private folder inside ``out_dir``
    (same filesystem, so every rename is atomic), ``staging`` = ``dir/new`` where the files of the
    set are written under their final names before `publish`."""
    out_dir: Path
    dir: Path
    field: str = "--out"       # the output folder's name in an error (the command's option)

    @property
    def staging(self) -> Path:
        d = self.dir / "new"
        d.mkdir(exist_ok=True)
        return d

    def publish(self, names: list[str]) -> dict:
        """Move ``staging/<name>`` for every name into ``out_dir``, ``names[-1]`` (render.json)
        last; returns {name: Path}. Journalled: the journal (names, which already existed) is
        written first; the old ``names[-1]`` is moved aside first (the old set stops looking
        complete), each old file is moved into ``dir/old`` before the new one is renamed in, and the
        rename of ``names[-1]`` is the commit. If this raises, the old set is put back at once; if
        the process dies, the next run that takes the lock puts it back (`_recover`). Either way
        the folder ends up with the complete old set or the complete new one, byte for byte."""
        for n in names:
            why = check_plain_name(n)
            if why:
                raise SSMCInputError(why, file=self.out_dir, field=n)
        if len({n.lower() for n in names}) != len(names):
            raise SSMCInputError(f"output names must be distinct, got {names}", file=self.out_dir)
        new, old = self.dir / "new", self.dir / "old"
        for n in names:
            if not (new / n).is_file():
                raise FileNotFoundError(f"{new / n}: not staged")
            with open(new / n, "rb+") as fh:
                os.fsync(fh.fileno())
            os.chmod(new / n, 0o666 & ~_umask())
        old.mkdir(exist_ok=True)
        check_outputs_ours(self.out_dir, names, field=self.field, under_lock=True)   # never over a file not ours
        had_old = [n for n in names if (self.out_dir / n).exists()]
        atomic_write_json(self.dir / _JOURNAL, {"names": names, "had_old": had_old})
        try:
            commit = names[-1]
            if commit in had_old:
                os.rename(self.out_dir / commit, old / commit)
            for n in names[:-1]:
                if n in had_old:
                    os.rename(self.out_dir / n, old / n)
                os.rename(new / n, self.out_dir / n)
            os.rename(new / commit, self.out_dir / commit)   # the commit point
        except BaseException:
            _roll_back(self.dir, self.out_dir)
            raise
        _fsync_dir(self.out_dir)
        shutil.rmtree(old, ignore_errors=True)
        _unlink_quiet(self.dir / _JOURNAL)
        return {n: self.out_dir / n for n in names}


#: The largest record of an earlier output set read (its render.json / summary.json; bytes)
_SET_RECORD_MAX_BYTES = 64 << 20


def _earlier_set(out_dir: Path, names) -> set:
    """The file names an earlier run of ours published in `out_dir` as one set with any of `names`:
    each of `names` that is a JSON file there (a regular file of at most 64 MiB) holding an object
    whose "files" (a {kind: name} object or a list) names itself -- the record every output set
    publishes last (render.json, summary.json) -- contributes the names it lists."""
    from .textread import read_bytes_bounded
    ours = set()
    for n in names:
        p = out_dir / n
        if not n.lower().endswith(".json") or not os.path.lexists(p) or os.path.islink(p):
            continue
        try:                          # a regular file, bounded, a FIFO swapped in neither blocks nor passes
            doc = json.loads(read_bytes_bounded(p, max_bytes=_SET_RECORD_MAX_BYTES, what="output record"))
        except (SSMCInputError, ValueError):
            continue
        files = doc.get("files") if isinstance(doc, dict) else None
        listed = files.values() if isinstance(files, dict) else files if isinstance(files, list) else ()
        listed = {x for x in listed if isinstance(x, str)}
        if n in listed:
            ours |= listed
    return ours


def foreign_outputs(out_dir, names) -> list[str]:
    """Those of `names` (plain file names) that exist in `out_dir` but that no earlier output set of
    ours there lists (`_earlier_set`: the set's render.json / summary.json names its files): a
    user's own file, a folder, a symbolic link."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    names = list(names)
    existing = [n for n in names if os.path.lexists(out_dir / n)]
    if not existing:
        return []
    ours = _earlier_set(out_dir, names)
    return [n for n in existing
            if (out_dir / n).is_symlink() or not (out_dir / n).is_file() or n not in ours]


def check_outputs_ours(out_dir, names, *, field: str = "--out", under_lock: bool = False) -> None:
    """SSMCInputError naming the first of `names` in `out_dir` that a run of ours did not write
    (`foreign_outputs`): an output replaces only an earlier output of this program, never a file it
    did not make. Called before the work (core.files.outputs' checks: skipped while a killed run's
    unfinished publication is in the folder, which the run's recovery puts back first) and by
    `OutputRun.publish` (`under_lock`, after that recovery)."""
    if not under_lock and any(p.is_dir() for p in Path(out_dir).glob(_RUN_PREFIX + "*")):
        return
    bad = foreign_outputs(out_dir, names)
    if bad:
        p = Path(out_dir) / bad[0]
        what = ("a folder" if p.is_dir() and not p.is_symlink() else "a symbolic link" if p.is_symlink()
                else "a file no earlier output set of ssmc there lists")
        raise SSMCInputError(f"{bad[0]!r} in the output folder is {what}: an output never replaces a file it did "
                             "not make; move it away or choose another folder", file=p, field=field)


def _roll_back(run_dir: Path, out_dir: Path) -> None:
    """Undo a publication that did not reach its commit (see `OutputRun.publish`); idempotent, so a
    recovery that is itself killed can be repeated."""
    try:
        j = json.loads((run_dir / _JOURNAL).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return                                    # nothing was moved yet
    names, had_old = j["names"], set(j["had_old"])
    if not (run_dir / "new" / names[-1]).exists():
        return                                    # committed: the new set is complete
    for n in names:
        if check_plain_name(n):
            continue                              # a damaged journal never decides where we write
        aside, staged, dest = run_dir / "old" / n, run_dir / "new" / n, out_dir / n
        if aside.exists():
            os.replace(aside, dest)               # the old file back (over the new one, if moved in)
        elif n not in had_old and not staged.exists():
            _unlink_quiet(dest)                   # a new file where there was none
    _fsync_dir(out_dir)
    _unlink_quiet(run_dir / _JOURNAL)


def _recover(out_dir: Path) -> list[Path]:
    """Under ``out_dir``'s lock: roll back every other run's unfinished publication and remove its
    folder (no other run can be alive: it would hold the lock), then remove dead temporaries."""
    done = []
    for p in sorted(out_dir.glob(_RUN_PREFIX + "*")):
        if p.is_dir() and not p.is_symlink():
            _roll_back(p, out_dir)
            shutil.rmtree(p, ignore_errors=True)
            done.append(p)
    return done + cleanup_stale_temps(out_dir)


def recover_output_dir(out_dir, *, what: str = "recovery", field: str = "--out") -> list[Path]:
    """Take ``out_dir``'s lock and do what every run does first (`_recover`): put back the old set
    of a publication a killed run left unfinished, remove dead runs' folders and temporaries.
    Returns what was removed. (For tools and tests; `output_run` does it itself.)"""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    with dir_lock(out_dir, what=what, field=field):
        return _recover(out_dir)


def _make_dirs(d: Path) -> list[Path]:
    """mkdir -p, returning the folders it created (outermost first)."""
    made = []
    for p in reversed([d, *d.parents]):
        if not p.exists():
            try:
                p.mkdir()
                made.append(p)
            except FileExistsError:   # another run made it meanwhile: not ours to remove
                pass
    return made


@contextlib.contextmanager
def output_run(out_dir, *, what: str = "render", field: str = "--out") -> Iterator[OutputRun]:
    """Everything a run writing into ``out_dir`` needs, in order: create ``out_dir`` if needed,
    take its lock (`dir_lock`: a second writer gets exit 2), recover what dead runs left
    (`_recover`), make the private folder ``out_dir/.ssmc-run.~<pid>-<host>~<random>.tmp``, and
    turn SIGTERM/SIGHUP into `Interrupted`. On every exit path: the private folder is removed, the
    lock released, and folders this call created are removed again if they are empty (a failed
    first run leaves nothing)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SSMCInputError("exists and is not a directory", file=out_dir, field=field)
    made = _make_dirs(out_dir)
    try:
        with signals_as_exceptions(), dir_lock(out_dir, what=what, field=field):
            _recover(out_dir)
            d = Path(tempfile.mkdtemp(prefix=f"{_RUN_PREFIX}{owner_tag()}", suffix=TEMP_MARK, dir=out_dir))
            try:
                yield OutputRun(out_dir=out_dir, dir=d, field=field)
            finally:
                _roll_back(d, out_dir)
                shutil.rmtree(d, ignore_errors=True)
    finally:
        for p in reversed(made):
            try:
                p.rmdir()
            except OSError:
                break

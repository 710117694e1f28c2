"""Parsing text files from someone else (JSON, TOML, CSV): every failure is an `SSMCInputError`.

The standard parsers fail in ways that are not their documented errors: ``json`` and ``tomllib``
recurse once per nesting level (a file of 100 000 ``[`` raises RecursionError), ``csv`` raises
``csv.Error`` for a cell longer than its field limit (131 072 characters), and reading a binary
file as text raises UnicodeDecodeError. These helpers turn each into a one-line error naming the
file (and entry/field where the caller knows them). Files are parsed, never executed.

- ``check_regular_file(path, max_bytes=, entry=, field=, what=)`` -> os.stat_result: the one check
  every reader makes before it opens a file (or hands its name to a library that opens it: OpenEXR,
  tifffile, numpy): it must be a regular file (symbolic links followed), not a directory, FIFO,
  device or socket (/dev/zero would be read until memory runs out, a FIFO blocks forever), and at
  most ``max_bytes`` bytes; otherwise an SSMCInputError that says which it is
- ``read_bytes_bounded(path, max_bytes=, entry=, field=, what=)`` -> bytes: the same checks on the
  opened descriptor (opened non-blocking, so a FIFO swapped in after the check cannot hang it),
  then at most ``max_bytes`` bytes read (a file that grows past it is refused)
- ``decode_text(raw, file=, entry=, what=)`` -> str (UTF-8, an optional BOM; NUL bytes refused)
- ``read_text(path, entry=, what=, max_bytes=MAX_TEXT_BYTES)`` -> str (`read_bytes_bounded` + decode)
- ``parse_json(text, file=, entry=, field=)`` -> object
- ``parse_toml(text, file=, entry=)`` -> dict (``tomllib.TOMLDecodeError`` for a syntax error,
  which callers report with the line; nesting too deep is an SSMCInputError)
- ``csv_cells(line, file=, entry=, delimiter=",")`` -> list[str] (one CSV record)
- ``sha256_file(path)`` -> str: the SHA-256 hex digest of a file read in 1 MiB chunks (provenance)
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import stat
import tomllib
from pathlib import Path

from ...errors import SSMCInputError

__all__ = ["sha256_file", "check_regular_file", "read_bytes_bounded", "decode_text", "read_text", "parse_json",
           "parse_toml", "csv_cells", "NESTING_MESSAGE", "MAX_TEXT_BYTES"]

#: Default size limit of a text input read whole (JSON, CSV, Markdown tables, @FILE parameters):
#: 64 MiB, far above any real one (the largest shipped: a few hundred KiB).
MAX_TEXT_BYTES = 64 << 20

NESTING_MESSAGE = "nested too deeply (arrays/tables inside each other beyond what the parser can follow)"


def file_kind(mode: int) -> str:
    """What a file that is not a regular file is, in words, from its ``st_mode``."""
    for test, name in ((stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"),
                       (stat.S_ISDIR, "directory")):
        if test(mode):
            return name
    return "special file"


def _check_stat(st: os.stat_result, path, *, max_bytes, entry, field, what) -> os.stat_result:
    if stat.S_ISDIR(st.st_mode):
        raise SSMCInputError(f"is a directory, not a {what}", file=path, entry=entry, field=field)
    if not stat.S_ISREG(st.st_mode):
        raise SSMCInputError(f"is a {file_kind(st.st_mode)}, not a regular file (a {what} must be one)",
                             file=path, entry=entry, field=field)
    if max_bytes is not None and st.st_size > max_bytes:
        raise SSMCInputError(f"file is {st.st_size} bytes; a {what} here is at most {max_bytes} bytes",
                             file=path, entry=entry, field=field)
    return st


def _os_error(exc: OSError, path, *, entry, field, what):
    if isinstance(exc, FileNotFoundError):
        if os.path.islink(path):
            return SSMCInputError(f"is a symbolic link to a missing file (-> {os.readlink(path)}), not a "
                                  f"{what}", file=path, entry=entry, field=field)
        return SSMCInputError("no such file", file=path, entry=entry, field=field)
    return SSMCInputError(f"cannot read: {exc.strerror or exc}", file=path, entry=entry, field=field)


def check_regular_file(path, *, max_bytes: int | None = None, entry=None, field="(file)",
                       what="file") -> os.stat_result:
    """``os.stat`` of ``path`` (symbolic links followed) if it is a regular file of at most
    ``max_bytes`` bytes; a missing file, a directory, FIFO, device or socket, or a larger file ->
    SSMCInputError saying which (nothing is opened: stat never blocks)."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise _os_error(exc, path, entry=entry, field=field, what=what) from None
    return _check_stat(st, path, max_bytes=max_bytes, entry=entry, field=field, what=what)


_OPEN_FLAGS = (os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
               | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0))


def read_bytes_bounded(path, *, max_bytes: int, entry=None, field="(file)", what="file") -> bytes:
    """The bytes of the regular file ``path`` (at most ``max_bytes``). Checked by `check_regular_file`
    first, then again on the opened descriptor (opened with O_NONBLOCK: a FIFO put in its place
    meanwhile neither blocks the open nor passes the check); a file that grows past ``max_bytes``
    while it is read is refused too."""
    check_regular_file(path, max_bytes=max_bytes, entry=entry, field=field, what=what)
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except OSError as exc:
        raise _os_error(exc, path, entry=entry, field=field, what=what) from None
    try:
        _check_stat(os.fstat(fd), path, max_bytes=max_bytes, entry=entry, field=field, what=what)
        chunks, n = [], 0
        while True:
            b = os.read(fd, min(1 << 20, max_bytes + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
            if n > max_bytes:
                raise SSMCInputError(f"grew past {max_bytes} bytes while being read; a {what} here is "
                                     f"at most {max_bytes} bytes", file=path, entry=entry, field=field)
    except OSError as exc:
        raise _os_error(exc, path, entry=entry, field=field, what=what) from None
    finally:
        os.close(fd)
    return b"".join(chunks)


def decode_text(raw: bytes, *, file=None, entry=None, field="(file)", what="text file") -> str:
    """UTF-8 text of ``raw`` (a leading BOM dropped); NUL bytes or invalid UTF-8 -> SSMCInputError
    (a UTF-16 or UTF-32 byte-order mark named as such: the file needs saving as UTF-8)."""
    for bom, enc in ((b"\xff\xfe\x00\x00", "UTF-32"), (b"\x00\x00\xfe\xff", "UTF-32"),
                     (b"\xff\xfe", "UTF-16"), (b"\xfe\xff", "UTF-16")):
        if raw.startswith(bom):
            raise SSMCInputError(f"{enc} text (byte-order mark {bom.hex(' ').upper()}): not a {what} in UTF-8; "
                                 "save it as UTF-8", file=file, entry=entry, field=field)
    if b"\x00" in raw:
        raise SSMCInputError(f"binary data (NUL bytes): not a {what}", file=file, entry=entry, field=field)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SSMCInputError(f"not UTF-8 text ({exc.reason} at byte {exc.start}): binary or wrongly "
                             f"encoded, not a {what}", file=file, entry=entry, field=field) from None


def read_text(path, *, entry=None, field="(file)", what="text file",
              max_bytes: int | None = MAX_TEXT_BYTES) -> str:
    """Read and decode a text file (`read_bytes_bounded`: regular files of at most ``max_bytes``
    bytes only, None = `MAX_TEXT_BYTES`); a missing, unreadable, special, oversized or binary file ->
    SSMCInputError."""
    raw = read_bytes_bounded(path, max_bytes=MAX_TEXT_BYTES if max_bytes is None else max_bytes,
                             entry=entry, field=field, what=what)
    return decode_text(raw, file=Path(path), entry=entry, field=field, what=what)


def parse_json(text: str, *, file=None, entry=None, field=None):
    """json.loads with syntax errors, a key twice in one object (json.loads would keep the last value
    silently) and too-deep nesting as SSMCInputError."""
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise SSMCInputError(f"not usable JSON: key {exc.args[0]!r} appears twice in one object (which value "
                             "is meant?)", file=file, entry=entry, field=field if field is not None else exc.args[0]) from None
    except json.JSONDecodeError as exc:
        raise SSMCInputError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}",
                             file=file, entry=entry, field=field) from None
    except RecursionError:
        raise SSMCInputError(f"not usable JSON: {NESTING_MESSAGE}", file=file, entry=entry,
                             field=field) from None


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs) -> dict:
    d = {}
    for k, v in pairs:
        if k in d:
            raise _DuplicateKey(k)
        d[k] = v
    return d


def parse_toml(text: str, *, file=None, entry=None, field="(syntax)") -> dict:
    """tomllib.loads; too-deep nesting -> SSMCInputError (a syntax error stays TOMLDecodeError)."""
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise SSMCInputError(f"not usable TOML: {NESTING_MESSAGE}", file=file, entry=entry,
                             field=field) from None


def csv_cells(line: str, *, file=None, entry=None, field=None, delimiter: str = ",") -> list[str]:
    """The cells of one CSV record; csv.Error (a cell over the field limit, a stray NUL) ->
    SSMCInputError."""
    try:
        return next(csv.reader(io.StringIO(line), delimiter=delimiter), [])
    except csv.Error as exc:
        raise SSMCInputError(f"not a readable CSV record: {exc}", file=file, entry=entry,
                             field=field) from None


def sha256_file(path) -> str:
    """SHA-256 hex digest of the file at `path`, read in 1 MiB chunks (provenance of inputs)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()

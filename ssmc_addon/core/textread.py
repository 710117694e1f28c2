"""Parsing text files from someone else (JSON, TOML, CSV): every failure is an `SSMCInputError`.

The standard parsers fail in ways that are not their documented errors: ``json`` and ``tomllib``
recurse once per nesting level (a file of 100 000 ``[`` raises RecursionError), ``csv`` raises
``csv.Error`` for a cell longer than its field limit (131 072 characters), and reading a binary
file as text raises UnicodeDecodeError. These helpers turn each into a one-line error naming the
file (and entry/field where the caller knows them). Files are parsed, never executed.

- ``decode_text(raw, file=, entry=, what=)`` -> str (UTF-8, an optional BOM; NUL bytes refused)
- ``read_text(path, entry=, what=, max_bytes=)`` -> str
- ``parse_json(text, file=, entry=, field=)`` -> object
- ``parse_toml(text, file=, entry=)`` -> dict (``tomllib.TOMLDecodeError`` for a syntax error,
  which callers report with the line; nesting too deep is an SSMCInputError)
- ``csv_cells(line, file=, entry=, delimiter=",")`` -> list[str] (one CSV record)
"""
from __future__ import annotations

import csv
import io
import json
import tomllib
from pathlib import Path

from ..errors import SSMCInputError

__all__ = ["decode_text", "read_text", "parse_json", "parse_toml", "csv_cells", "NESTING_MESSAGE"]

NESTING_MESSAGE = "nested too deeply (arrays/tables inside each other beyond what the parser can follow)"


def decode_text(raw: bytes, *, file=None, entry=None, field="(file)", what="text file") -> str:
    """UTF-8 text of ``raw`` (a leading BOM dropped); NUL bytes or invalid UTF-8 -> SSMCInputError."""
    if b"\x00" in raw:
        raise SSMCInputError(f"binary data (NUL bytes): not a {what}", file=file, entry=entry, field=field)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SSMCInputError(f"not UTF-8 text ({exc.reason} at byte {exc.start}): binary or wrongly "
                             f"encoded, not a {what}", file=file, entry=entry, field=field) from None


def read_text(path, *, entry=None, field="(file)", what="text file", max_bytes: int | None = None) -> str:
    """Read and decode a text file; a missing/unreadable/oversized/binary file -> SSMCInputError."""
    path = Path(path)
    try:
        if max_bytes is not None and path.stat().st_size > max_bytes:
            raise SSMCInputError(f"file is {path.stat().st_size} bytes; a {what} here is at most "
                                 f"{max_bytes} bytes", file=path, entry=entry, field=field)
        raw = path.read_bytes()
    except IsADirectoryError:
        raise SSMCInputError(f"is a directory, not a {what}", file=path, entry=entry, field=field) from None
    except OSError as exc:
        raise SSMCInputError(f"cannot read: {exc.strerror or exc}", file=path, entry=entry,
                             field=field) from None
    return decode_text(raw, file=path, entry=entry, field=field, what=what)


def parse_json(text: str, *, file=None, entry=None, field=None):
    """json.loads with syntax errors and too-deep nesting as SSMCInputError."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SSMCInputError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}",
                             file=file, entry=entry, field=field) from None
    except RecursionError:
        raise SSMCInputError(f"not usable JSON: {NESTING_MESSAGE}", file=file, entry=entry,
                             field=field) from None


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

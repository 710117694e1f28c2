"""Errors shared by the core and the Blender layer.

`SSMCInputError` is bad input (a file, a parameter, a scene setting): the command line maps it to
exit status 2 with a one-line message; operators report it with `self.report({'ERROR'}, ...)`.
Every message names what is wrong: the file, the entry (SSMC code, row, key) and the field.
"""
from __future__ import annotations


class SSMCInputError(ValueError):
    """Bad user input. `str(err)` is one line: "FILE: entry ENTRY: field FIELD: message"."""

    def __init__(self, message: str, *, file=None, entry=None, field=None):
        self.message = message
        self.file = None if file is None else str(file)
        self.entry = entry
        self.field = field
        super().__init__(self.__str__())

    def __str__(self) -> str:
        parts = []
        if self.file is not None:
            parts.append(self.file)
        if self.entry is not None:
            parts.append(f"entry {self.entry}")
        if self.field is not None:
            parts.append(f"field '{self.field}'")
        parts.append(self.message)
        return ": ".join(parts)

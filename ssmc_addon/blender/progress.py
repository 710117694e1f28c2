"""Operator progress feedback: Blender's progress bar (`wm.progress_begin/update/end`) plus a
status-bar line, for operators whose work reports `progress(fraction, message)`."""
from __future__ import annotations

import contextlib


@contextlib.contextmanager
def operator_progress(context, label: str, steps: int = 1000):
    """Yield `progress(frac, msg)`; frac in [0, 1] drives the progress bar, msg the status bar as
    "<label>: <msg>". The bar and the status text are cleared on exit, also on an exception."""
    wm = context.window_manager
    wm.progress_begin(0, steps)

    def progress(frac, msg):
        wm.progress_update(int(steps * max(0.0, min(1.0, frac))))
        if context.workspace is not None:
            context.workspace.status_text_set(f"{label}: {msg}")

    try:
        yield progress
    finally:
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

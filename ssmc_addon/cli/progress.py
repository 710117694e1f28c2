"""Terminal progress for long commands: a `progress(fraction, message)` callback that prints
"ssmc <command>: <message>" to `stream` at most every 2 s (and always at the end)."""
from __future__ import annotations

import time


def throttled(stream, command: str, *, percent: bool = False, every_s: float = 2.0):
    """The callback; `percent` appends " (NN %)" of the fraction."""
    state = {"t": 0.0}

    def cb(frac, msg):
        now = time.perf_counter()
        if now - state["t"] > every_s or frac >= 1.0:
            state["t"] = now
            tail = f" ({100 * frac:.0f} %)" if percent else ""
            print(f"ssmc {command}: {msg}{tail}", file=stream, flush=True)
    return cb

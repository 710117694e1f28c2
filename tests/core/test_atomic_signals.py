"""core.atomic.signals_as_exceptions / raise_if_interrupted: a signal is an exception, and one that
foreign code swallowed (Blender prints an exception raised inside Cycles' Python engine) is raised
again at the next check."""
import os
import signal

import pytest

from ssmc_addon.core import atomic


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_swallowed_signal_is_raised_again(name):
    sig = getattr(signal, name)
    before = signal.getsignal(sig)
    with pytest.raises(atomic.Interrupted) as exc:
        with atomic.signals_as_exceptions():
            try:                                   # what Blender does with a callback's exception
                os.kill(os.getpid(), sig)
                for _ in range(1000):              # the handler runs at the next bytecode
                    pass
            except BaseException:
                pass
            atomic.raise_if_interrupted()
    assert exc.value.signum == sig and isinstance(exc.value, KeyboardInterrupt)
    assert signal.getsignal(sig) is before         # the handler is restored
    atomic.raise_if_interrupted()                  # and nothing is pending outside


def test_no_signal_nothing_raised():
    with atomic.signals_as_exceptions():
        atomic.raise_if_interrupted()

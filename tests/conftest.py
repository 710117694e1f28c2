"""Test harness. Markers come from the directory: tests/core -> core (no bpy), tests/blender ->
blender, tests/render -> render (and blender). Blender tests get Blender reset to empty factory
settings before and after each test, with node groups and orphan data purged."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SHARED = (ROOT.parent / "shared")  # ../shared beside the checkout (gonio data, reference)

# Hypothesis profiles (issue #25 item 18). "ci", the default of ./ssmc test and .ci/run: derandomised
# (the same examples on every run and every machine, so a green suite stays green; a fresh clone
# once failed by the luck of the draw) and no example database written into the checkout.
# "explore": randomised (new examples each run, to look for new failures), selected with
# SSMC_HYPOTHESIS_PROFILE=explore. Registered here, before any test module is imported, because
# @settings(...) on a test inherits every field it does not set (derandomize among them) from the
# profile loaded when its module is imported.
HYPOTHESIS_PROFILE_ENV = "SSMC_HYPOTHESIS_PROFILE"
try:
    from hypothesis import settings as _hyp_settings
except ImportError:  # pragma: no cover - hypothesis is pinned in both series' test requirements
    _hyp_settings = None
if _hyp_settings is not None:
    _hyp_settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
    _hyp_settings.register_profile("explore", derandomize=False, database=None, print_blob=True)
    _profile = os.environ.get(HYPOTHESIS_PROFILE_ENV, "ci")
    if _profile not in ("ci", "explore"):
        raise pytest.UsageError(f"{HYPOTHESIS_PROFILE_ENV}={_profile!r}: expected 'ci' or 'explore'")
    _hyp_settings.load_profile(_profile)

_MARK_BY_DIR = {"core": ("core",), "blender": ("blender",), "render": ("render", "blender")}


def pytest_collection_modifyitems(config, items):
    for item in items:
        parts = Path(str(item.fspath)).relative_to(ROOT / "tests").parts
        for mark in _MARK_BY_DIR.get(parts[0] if len(parts) > 1 else "", ()):
            item.add_marker(getattr(pytest.mark, mark))


def reset_blender():
    """Empty factory settings, no node groups, no orphan data, and the add-on's own classes
    unregistered if a test left them registered (so one failing test cannot leak into the next)."""
    import bpy
    layer = sys.modules.get("ssmc_addon.blender")
    if layer is not None and getattr(layer, "_registered", None):
        layer.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for ng in list(bpy.data.node_groups):
        bpy.data.node_groups.remove(ng)
    bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)


@pytest.fixture(autouse=True)
def _blender_state(request):
    """Reset Blender around every blender/render test; core tests never touch bpy."""
    if request.node.get_closest_marker("blender") is None:
        yield
        return
    reset_blender()
    yield
    reset_blender()


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.fail(f"shared data directory not found at {SHARED}")
    return SHARED


@pytest.fixture
def series() -> str:
    return os.environ.get("SSMC_SERIES", "current")


# The bpy 4.5 (Python 3.11) test process stayed alive after the whole suite had passed, idle with
# four threads waiting (seen in CI since the Dask scale-out tests; the current series exits). So
# once pytest has finished and printed its summary, the process ends with pytest's own exit
# status instead of waiting on threads at interpreter shutdown.
_SESSION = {}


def pytest_sessionfinish(session, exitstatus):
    _SESSION["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if "status" in _SESSION and os.environ.get("SSMC_TEST_HARD_EXIT", "1") == "1":
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_SESSION["status"])

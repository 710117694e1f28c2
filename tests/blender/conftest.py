"""Fixtures of the Blender-layer tests."""
from __future__ import annotations

import pytest


@pytest.fixture
def registered(tmp_path, monkeypatch):
    """The add-on registered for one test (tests/conftest.py unregisters it should the test fail
    first), with the thumbnail cache in the test's own folder (core.materials.previews.ENV_CACHE)."""
    import ssmc_addon
    from ssmc_addon.core.materials import previews
    monkeypatch.setenv(previews.ENV_CACHE, str(tmp_path / "cache"))
    ssmc_addon.register()
    yield
    ssmc_addon.unregister()

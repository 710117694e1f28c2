"""register()/unregister() of the whole add-on: twice in a row without errors or leftovers, and
loud on failure (the exception propagates and nothing stays registered)."""
from __future__ import annotations

import json

import bpy
import pytest

import ssmc_addon
from ssmc_addon import blender as layer


def _ssmc_types():
    return sorted(n for n in dir(bpy.types) if n.startswith("SSMC_"))


def _help_menu_funcs():
    return len(getattr(bpy.types.TOPBAR_MT_help, "_dyn_ui_initialize")())


def test_register_unregister_twice_leaves_nothing():
    before_types, before_menu = _ssmc_types(), _help_menu_funcs()
    for _ in range(2):
        ssmc_addon.register()
        assert "SSMC_OT_about" in _ssmc_types()
        assert hasattr(bpy.ops.ssmc, "about")
        ssmc_addon.unregister()
        assert _ssmc_types() == before_types
        assert _help_menu_funcs() == before_menu


def test_register_twice_in_a_row_does_not_duplicate():
    ssmc_addon.register()
    n_menu = _help_menu_funcs()
    try:
        ssmc_addon.register()
        assert _help_menu_funcs() == n_menu
    finally:
        ssmc_addon.unregister()
    ssmc_addon.unregister()  # a second unregister is harmless


def test_every_module_has_the_registration_interface():
    for mod in layer._modules():
        classes = getattr(mod, "CLASSES", ())
        assert isinstance(classes, tuple), f"{mod.__name__}.CLASSES must be a tuple"
        assert callable(getattr(mod, "register_extra", lambda: None))


def test_register_failure_is_loud_and_rolls_back(monkeypatch):
    import types as _t

    class SSMC_OT_zz_ok(bpy.types.Operator):
        bl_idname = "ssmc.zz_ok"
        bl_label = "ok"

    def boom():
        raise RuntimeError("broken register_extra")

    fake = _t.SimpleNamespace(__name__="fake", CLASSES=(SSMC_OT_zz_ok,), register_extra=boom)
    real = layer._modules
    monkeypatch.setattr(layer, "_modules", lambda: real() + [fake])
    before = _ssmc_types()
    with pytest.raises(RuntimeError, match="broken register_extra"):
        ssmc_addon.register()
    assert _ssmc_types() == before
    assert layer._registered == []


def test_about_operator_reports_versions():
    ssmc_addon.register()
    try:
        assert bpy.ops.ssmc.about() == {"FINISHED"}
        rep = json.loads(bpy.context.window_manager["ssmc_about"])
        assert rep["ssmc_addon"] == ssmc_addon.__version__
        assert rep["blender"] == bpy.app.version_string
        assert all(rep["dependencies"][d] for d in ("scipy", "colour-science", "OpenEXR"))
    finally:
        ssmc_addon.unregister()

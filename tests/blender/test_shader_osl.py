"""OSL back end: nodes/osl/ holds the generated reference sources (kept current), they compile with
Cycles' own OSL compiler under the pip bpy (oslquery made importable by compat), and the script
node exposes the program's inputs and outputs as sockets."""
import bpy
import pytest

from ssmc_addon.blender import compat, osl
from ssmc_addon.core.files import paths


def test_reference_osl_sources_are_current():
    for name, src in osl.reference_sources().items():
        f = paths.NODES_DIR / "osl" / name
        assert f.is_file(), f"{f} missing: run ssmc_addon.blender.osl.write_reference_sources()"
        assert f.read_text() == src, f"{f} is stale: run ssmc_addon.blender.osl.write_reference_sources()"


@pytest.mark.parametrize("name", sorted(osl.REFERENCE_FLAGS))
def test_reference_sources_compile_and_expose_sockets(name):
    mat = bpy.data.materials.new("osl")
    tree = compat.set_material_use_nodes(mat)
    txt = bpy.data.texts.new(name)
    txt.from_string((paths.NODES_DIR / "osl" / name).read_text())
    compat.ensure_oslquery_importable()
    node = tree.nodes.new("ShaderNodeScript")
    node.mode = "INTERNAL"
    node.script = txt
    osl._compile(node)
    assert node.bytecode
    assert {"sun", "w", "gam", "b0", "h", "xi"} <= {s.name for s in node.inputs}
    assert {"reff", "emit", "reff_diffuse", "reff_specular", "thermal", "sky"} == {s.name for s in node.outputs}
    assert not any("htab" in s.name or "smith" in s.name for s in node.inputs)   # tables get no socket


def test_broken_osl_reports_the_compiler_error():
    mat = bpy.data.materials.new("bad")
    tree = compat.set_material_use_nodes(mat)
    txt = bpy.data.texts.new("bad.osl")
    txt.from_string("shader bad(output color c = 0) { c = undefined_thing; }\n")
    compat.ensure_oslquery_importable()
    node = tree.nodes.new("ShaderNodeScript")
    node.mode = "INTERNAL"
    node.script = txt
    with pytest.raises(RuntimeError, match="OSL compile"):
        osl._compile(node)

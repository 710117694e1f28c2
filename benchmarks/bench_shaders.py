"""Benchmark of the SSMC shaders (issue #5): render time side by side, and the sky-term error.

Part 1 -- Cycles render time, one process, same terrain and samples for every configuration:
a 256 x 256-vertex synthetic heightfield (ridges + noise, 130k triangles), orthographic camera,
sun at 40 deg zenith, black world, CPU, fixed threads. Configurations: Principled BSDF (baseline),
plain Diffuse BSDF, the SSMC material (opposition, roughness, specular, thermal) as SVM nodes and
as OSL with each H-function, with and without pruning, the same material without roughness and
specular (a smooth entry: diffuse + opposition), SVM with the sky term (AO), and method "lut"
(the same material baked per pass into a sensor-view table for the orthographic camera, each H,
with and without pruning). Every configuration is rendered once to warm up
(kernel/OSL compile), then ROUNDS times in alternating order; the median is reported, as a ratio
to the Principled baseline measured in the same rounds.

Part 2 -- sky-term approximation error against the core (numpy, no Blender): for a facet tilted by
beta under a uniform sky (black below the horizon), the exact radiance
L Int_{sky, N.w > 0} f(w, v) (N.w) dw against the shader's L r_hd(mu) x AO with
AO = (1 + cos beta)/2 (the cosine-weighted visible fraction Cycles' AO node returns for a flat
horizon).

Part 5 (``--parts floor``) -- the table method's cost floor: Principled, plain Diffuse, a Diffuse
fed only by the table's Mapping + 'Sphere' lookup (3 nodes; a cost floor, not a shader) and the
LUT groups of a smooth and of the full material (without thermal), side by side, with bounces 0
(part 1 uses 2 bounces, where render time also depends on each material's albedo through Russian
roulette: Principled's default 0.8 grey keeps more bounce paths than the darker SSMC material).

Part 4 (``--compare REV``) -- the SVM groups built by the program and emitter at git revision REV
against the current ones, same process, scene and group-node values (a speed change measured
side by side); ``--parts compare --compare REV`` runs only that part.

Usage: ./ssmc bench shaders   (or .venv/bin/python benchmarks/bench_shaders.py [--quick])
Writes benchmarks/results/bench_shaders.json and bench_shaders.png (+ the command line).
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"

FULL = dict(w=[0.55, 0.35, 0.25], h=0.06, xi=-0.25, theta_bar=20, n=1.5, s=5.0, temperature=300.0)
BANDS = {"j": (1500.0, 1800.0, 1600.0), "e_sky": (60.0, 90.0, 120.0), "wavelength_um": (0.65, 0.55, 0.45)}
SUN_ZENITH = 40.0


def log(msg):
    print(msg, flush=True)


# ---------------------------------------------------------------- part 1: render time
def terrain_mesh(n=256, size=256.0):
    import bpy
    rng = np.random.default_rng(0)
    x = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(x, x)
    Z = 25 * np.sin(X / 30.0) * np.cos(Y / 45.0) + 10 * np.sin((X + Y) / 12.0) + rng.normal(0, 0.8, X.shape)
    verts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1).astype(np.float32)
    i = np.arange(n - 1)
    I, J = np.meshgrid(i, i, indexing="ij")
    a = (I * n + J).ravel()
    quads = np.stack([a, a + 1, a + n + 1, a + n], axis=1)
    me = bpy.data.meshes.new("bench terrain")
    me.vertices.add(len(verts))
    me.vertices.foreach_set("co", verts.ravel())
    me.loops.add(quads.size)
    me.loops.foreach_set("vertex_index", quads.ravel().astype(np.int32))
    me.polygons.add(len(quads))
    me.polygons.foreach_set("loop_start", np.arange(0, quads.size, 4, dtype=np.int32))
    me.polygons.foreach_set("loop_total", np.full(len(quads), 4, dtype=np.int32))
    me.update()
    me.validate()
    return me


def setup_scene(res, samples):
    import bpy
    from ssmc_addon.blender import compat
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    ob = bpy.data.objects.new("bench terrain", terrain_mesh())
    scene.collection.objects.link(ob)
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 250.0
    cam.location = (0, 0, 300)
    scene.collection.objects.link(cam)
    scene.camera = cam
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.rotation_euler = (math.radians(SUN_ZENITH), 0, 0)
    sun.data.angle = 0.0
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("black")
    wt = compat.set_material_use_nodes(world)
    wt.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x = r.resolution_y = res
    r.threads_mode = "FIXED"
    r.threads = int(os.environ.get("SSMC_BENCH_THREADS", "2"))
    c = scene.cycles
    c.device = "CPU"
    c.samples = samples
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.max_bounces = 2
    c.light_sampling_threshold = 0.0
    return scene, ob, sun


def to_sun_of(sun):
    import bpy
    import mathutils
    bpy.context.view_layer.update()          # matrix_world of a just-rotated lamp is stale until then
    return tuple((sun.matrix_world.to_3x3() @ mathutils.Vector((0, 0, 1))).normalized())


def make_materials(sun):
    import bpy
    from ssmc_addon.blender import compat, materials
    from ssmc_addon.core.physics.params import HapkeParams
    p = HapkeParams.from_dict(FULL, nbands=3)
    to_sun = to_sun_of(sun)
    out, reports = {}, {}

    m = bpy.data.materials.new("principled")
    compat.set_material_use_nodes(m)
    out["Principled BSDF (baseline)"] = ("svm", m)
    m = bpy.data.materials.new("diffuse")
    t = compat.set_material_use_nodes(m)
    for n in list(t.nodes):
        t.nodes.remove(n)
    d = t.nodes.new("ShaderNodeBsdfDiffuse")
    o = t.nodes.new("ShaderNodeOutputMaterial")
    t.links.new(d.outputs[0], o.inputs["Surface"])
    out["Diffuse BSDF"] = ("svm", m)
    for method in ("svm", "osl"):
        for hf in ("hapke1981", "hapke2002", "exact"):
            for tol in (0.0, 0.02):
                label = f"SSMC {method.upper()} {hf}" + (" pruned(0.02)" if tol else " full")
                m = bpy.data.materials.new(label)
                rep = materials.build_material(m, p, BANDS, to_sun,
                                               {"method": method, "h_function": hf, "prune_tol": tol})
                out[label] = (method, m)
                reports[label] = {"terms": rep.terms, "node_count": rep.node_count,
                                  "left_out": [(x.term, x.bound_rel) for x in rep.pruned]}
    # the sensor-view table (method "lut", core/shading/shaderlut.py): the camera is orthographic, so every
    # pixel shares one view direction (the camera's +Z, towards the sensor)
    from ssmc_addon.blender import lut
    to_view = lut.view_direction_of(bpy.context.scene.camera)
    for hf in ("hapke1981", "hapke2002", "exact"):
        for tol in (0.0, 0.02):
            label = f"SSMC LUT {hf}" + (" pruned(0.02)" if tol else " full")
            m = bpy.data.materials.new(label)
            rep = materials.build_material(m, p, BANDS, to_sun, {"method": "lut", "h_function": hf, "prune_tol": tol},
                                           to_view_world=to_view)
            out[label] = ("svm", m)
            reports[label] = {"terms": rep.terms, "node_count": rep.node_count, "method": rep.method,
                              "table_size": rep.table_size, "table_error_rel": rep.table_error,
                              "left_out": [(x.term, x.bound_rel) for x in rep.pruned]}
    smooth = HapkeParams.from_dict({k: v for k, v in FULL.items() if k not in ("theta_bar", "s", "n")}, nbands=3)
    for hf in ("hapke1981", "exact"):
        label = f"SSMC SVM {hf} smooth (diffuse+opp)"
        m = bpy.data.materials.new(label)
        rep = materials.build_material(m, smooth, BANDS, to_sun, {"h_function": hf, "prune_tol": 1e-3})
        out[label] = ("svm", m)
        reports[label] = {"terms": rep.terms, "node_count": rep.node_count,
                          "left_out": [(x.term, x.bound_rel) for x in rep.pruned]}
    m = bpy.data.materials.new("sky")
    rep = materials.build_material(m, p, BANDS, to_sun, {"h_function": "exact", "sky": True, "ao_samples": 4})
    out["SSMC SVM exact full + sky(AO 4)"] = ("svm", m)
    reports["SSMC SVM exact full + sky(AO 4)"] = {"terms": rep.terms, "node_count": rep.node_count,
                                                  "left_out": [(x.term, x.bound_rel) for x in rep.pruned]}
    m = bpy.data.materials.new("sky lut")
    rep = materials.build_material(m, p, BANDS, to_sun, {"method": "lut", "h_function": "exact", "sky": True,
                                                         "ao_samples": 4}, to_view_world=to_view)
    out["SSMC LUT exact full + sky(AO 4)"] = ("svm", m)
    reports["SSMC LUT exact full + sky(AO 4)"] = {"terms": rep.terms, "node_count": rep.node_count,
                                                  "method": rep.method, "table_size": rep.table_size,
                                                  "table_error_rel": rep.table_error,
                                                  "left_out": [(x.term, x.bound_rel) for x in rep.pruned]}
    return out, reports


def time_render(scene, ob, method, mat):
    import bpy
    ob.data.materials.clear()
    ob.data.materials.append(mat)
    scene.cycles.shading_system = method == "osl"
    t = time.perf_counter()
    bpy.ops.render.render(write_still=False)
    return time.perf_counter() - t


def time_side_by_side(scene, ob, mats, rounds, extra=None, what="warm-up"):
    """Render every configuration once (kernel/OSL compile), then `rounds` times in alternating
    order; rows with the median and its ratio to "Principled BSDF (baseline)" of the same rounds.
    mats: label -> (method, material); extra: label -> fields added to that row."""
    extra = extra or {}
    labels = list(mats)
    times = {k: [] for k in labels}
    log(f"{what}: {len(labels)} configurations")
    for k in labels:
        time_render(scene, ob, *mats[k])
    for r in range(rounds):
        for k in (labels if r % 2 == 0 else labels[::-1]):
            times[k].append(time_render(scene, ob, *mats[k]))
        log(f"round {r + 1}/{rounds} done")
    base = statistics.median(times["Principled BSDF (baseline)"])
    rows = []
    for k in labels:
        med = statistics.median(times[k])
        row = {"config": k, "median_s": med, "times_s": times[k], "ratio_to_principled": med / base, **extra.get(k, {})}
        rows.append(row)
        nodes = f"   nodes {row['node_count']}" if row.get("node_count") is not None else ""
        log(f"{k:44s} {med:7.3f} s   x{med / base:5.3f} of Principled{nodes}")
    return rows


def bench_render(res, samples, rounds, only=None):
    scene, ob, sun = setup_scene(res, samples)
    mats, reports = make_materials(sun)
    labels = [k for k in mats if k == "Principled BSDF (baseline)" or not only
              or any(s in k for s in only)]
    return time_side_by_side(scene, ob, {k: mats[k] for k in labels}, rounds, reports)


# ---------------------------------------------------------------- part 4: against an older group
def _module_at(rev, relpath, modname):
    """The module `relpath` as it was at git revision `rev` (read with `git show`, never written)."""
    import importlib.util
    import subprocess
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{relpath}"], check=True,
                         capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader(modname, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = modname.rpartition(".")[0]
    exec(compile(src, f"{rev}:{relpath}", "exec"), mod.__dict__)   # our own code at that commit
    return mod


def bench_compare(rev, res, samples, rounds):
    """SVM groups built from the program and emitter at `rev` against the current ones, same
    process, scene, materials and group-node values; ratios to Principled in the same rounds."""
    import subprocess
    import bpy
    from ssmc_addon.blender import compat, materials
    from ssmc_addon.core.shading import shaderexpr, shaderparams
    from ssmc_addon.core.physics.params import HapkeParams
    old_nb = _module_at(rev, "ssmc_addon/blender/nodebuild.py", "ssmc_addon.blender._nodebuild_old")
    old_src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:nodes/groups/hapke_shepard.ssmc"],
                             check=True, capture_output=True, text=True).stdout
    scene, ob, sun = setup_scene(res, samples)
    to_sun = to_sun_of(sun)
    p = HapkeParams.from_dict(FULL, nbands=3)
    m = bpy.data.materials.new("principled")
    compat.set_material_use_nodes(m)
    mats, nodes = {"Principled BSDF (baseline)": m}, {}
    for hf in ("hapke1981", "hapke2002", "exact"):
        for tol in (0.0, 0.02):
            st = {"method": "svm", "h_function": hf, "prune_tol": tol}
            label = f"SVM {hf}" + (" pruned(0.02)" if tol else " full")
            mo = bpy.data.materials.new("old " + label)
            rep = materials.build_material(mo, p, BANDS, to_sun, st)
            prog = shaderexpr.compile_program(old_src, rep.flags, name="hapke_shepard")
            img = {"htable": None, "smithf": materials.ensure_smith_image() if prog.uses("smithf") else None}
            g = old_nb.build_svm_group(f"old {rev[:7]} {label}", prog, img)
            node = mo.node_tree.nodes[materials.NODE_GROUP]
            node.node_tree = g
            materials._set_inputs(node, prog, shaderparams.input_values(p, BANDS, to_sun, st))
            mats[f"{label} @{rev[:7]}"] = mo
            nodes[f"{label} @{rev[:7]}"] = len(g.nodes)
            mn = bpy.data.materials.new("new " + label)
            nodes[f"{label} now"] = materials.build_material(mn, p, BANDS, to_sun, st).node_count
            mats[f"{label} now"] = mn
    return time_side_by_side(scene, ob, {k: ("svm", m) for k, m in mats.items()}, rounds,
                             {k: {"node_count": nodes.get(k)} for k in mats}, what=f"compare with {rev}: warm-up")


# ---------------------------------------------------------------- part 5: the lookup floor
def bench_floor(res, samples, rounds):
    """What a table shader cannot go below: side by side with Principled, the plain Diffuse BSDF,
    a Diffuse fed only by the LUT's own Mapping + 'Sphere' image lookup (3 nodes, no division, no
    specular lobe: not a correct shader, a cost floor), and the LUT groups of a smooth (7 nodes)
    and of the full material without thermal (14 nodes). Bounces 0: with bounces, render time
    also depends on the albedo (Russian roulette ends dark paths sooner), and the floor material's
    colour is not the others'; without them every shading point costs one shader evaluation and
    one shadow ray, whatever its colour."""
    import bpy
    from ssmc_addon.blender import compat, lut, materials
    from ssmc_addon.core.physics.params import HapkeParams
    scene, ob, sun = setup_scene(res, samples)
    scene.cycles.max_bounces = 0
    to_sun, to_view = to_sun_of(sun), lut.view_direction_of(scene.camera)
    full = HapkeParams.from_dict({k: v for k, v in FULL.items() if k != "temperature"}, nbands=3)
    smooth = HapkeParams.from_dict({k: v for k, v in FULL.items() if k not in ("theta_bar", "s", "n", "temperature")},
                                   nbands=3)
    mats, nodes = {}, {}

    def plain(label, idname):
        m = bpy.data.materials.new(label)
        t = compat.set_material_use_nodes(m)
        for n in list(t.nodes):
            t.nodes.remove(n)
        b = t.nodes.new(idname)
        t.links.new(b.outputs[0], t.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
        mats[label] = m
        return m, t, b

    plain("Principled BSDF (baseline)", "ShaderNodeBsdfPrincipled")
    plain("Diffuse BSDF", "ShaderNodeBsdfDiffuse")
    for label, p in (("LUT smooth (diffuse+opp)", smooth), ("LUT full, no thermal", full)):
        m = bpy.data.materials.new(label)
        rep = materials.build_material(m, p, BANDS, to_sun, {"method": "lut"}, to_view_world=to_view)
        mats[label], nodes[label] = m, rep.node_count
    grp = bpy.data.node_groups[lut.group_name(mats["LUT smooth (diffuse+opp)"])]
    m, t, d = plain("floor: Mapping + Sphere lookup -> Diffuse", "ShaderNodeBsdfDiffuse")
    g = t.nodes.new("ShaderNodeNewGeometry")
    mp = t.nodes.new("ShaderNodeMapping")
    for k in ("Location", "Rotation", "Scale"):
        mp.inputs[k].default_value = grp.nodes["mapping"].inputs[k].default_value
    tex = t.nodes.new("ShaderNodeTexImage")
    tex.image, tex.projection, tex.interpolation, tex.extension = grp.nodes["table"].image, "SPHERE", "Linear", "EXTEND"
    t.links.new(g.outputs["Normal"], mp.inputs["Vector"])
    t.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
    t.links.new(tex.outputs["Color"], d.inputs["Color"])
    nodes["floor: Mapping + Sphere lookup -> Diffuse"] = 3
    return time_side_by_side(scene, ob, {k: ("svm", m) for k, m in mats.items()}, rounds,
                             {k: {"node_count": nodes.get(k)} for k in mats})


# ---------------------------------------------------------------- part 2: sky error
def sky_error(n_mu=48, n_phi=96):
    from ssmc_addon.core.physics import geometry, hapke
    from ssmc_addon.core.physics.params import HapkeParams
    mats = {"full": FULL, "smooth": dict(w=[0.3, 0.6, 0.9], h=0.1, xi=-0.2),
            "bright rough": dict(w=[0.95, 0.9, 0.85], h=0.05, xi=0.2, theta_bar=30)}
    y, wy = np.polynomial.legendre.leggauss(n_mu)
    u = 0.5 * (y + 1)
    mu_l, wmu = u * u, 0.5 * wy * 2 * u                 # local incidence cosines on the facet hemisphere
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    wphi = 2 * np.pi / n_phi
    rows = []
    for name, d in mats.items():
        p = HapkeParams.from_dict(d, nbands=3)
        for beta in (0.0, 15.0, 30.0, 45.0, 60.0):
            b = math.radians(beta)
            N = np.array([math.sin(b), 0.0, math.cos(b)])
            t1 = np.array([math.cos(b), 0.0, -math.sin(b)])
            t2 = np.array([0.0, 1.0, 0.0])
            for view_e in (0.0, 30.0, 60.0):
                ve = math.radians(view_e)
                V = np.array([math.sin(ve) * 0.6, math.sin(ve) * 0.8, math.cos(ve)])   # world view dir
                M, P = np.meshgrid(mu_l, phi, indexing="ij")
                S = np.sqrt(1 - M * M)
                W = (M[..., None] * N + (S * np.cos(P))[..., None] * t1 + (S * np.sin(P))[..., None] * t2)
                sky = W[..., 2] > 0                         # above the horizon; ground is black
                geom = geometry.geometry_from_vectors(np.broadcast_to(N, W.shape), W, np.broadcast_to(V, W.shape))
                f = hapke.diffuse_brdf(p, geom, "exact") + hapke.specular_brdf(p, geom)
                wts = (wmu[:, None] * wphi * M * sky)[..., None]
                exact = np.sum(f * wts, axis=(0, 1))       # per unit sky radiance L
                mu = float(N @ V)
                rhd = hapke.hemispherical_directional_r(p, mu, "exact")
                approx = rhd * (1 + math.cos(b)) / 2
                rel = approx / exact - 1
                rows.append({"material": name, "slope_deg": beta, "view_zenith_deg": view_e, "mu": mu,
                             "exact_per_L": exact.tolist(), "approx_per_L": np.asarray(approx).tolist(),
                             "rel_error": np.asarray(rel).tolist()})
    return rows


# ---------------------------------------------------------------- part 3: per-pass update cost
def bench_update(repeats=20):
    """build_material (first pass) against update_bands (each later pass: new w, J, B(T)),
    same material and process; medians over `repeats`."""
    import bpy
    from ssmc_addon.blender import materials
    from ssmc_addon.core.physics.params import HapkeParams
    bpy.ops.wm.read_factory_settings(use_empty=True)
    rows = []
    for method in ("svm", "osl"):
        p = HapkeParams.from_dict(FULL, nbands=3)
        builds, updates = [], []
        for k in range(repeats):
            for m in list(bpy.data.materials):
                bpy.data.materials.remove(m)
            for g in list(bpy.data.node_groups):
                bpy.data.node_groups.remove(g)
            mat = bpy.data.materials.new("upd")
            t = time.perf_counter()
            materials.build_material(mat, p, BANDS, (0, 0, 1), {"method": method, "h_function": "exact"})
            builds.append(time.perf_counter() - t)
            p2 = p.replace(w=np.clip(np.asarray(p.w) * (0.9 + 0.01 * k), 0, 1))
            t = time.perf_counter()
            materials.update_bands(mat, p2, dict(BANDS, j=(1400.0 + k, 1700.0, 1500.0)), (0, 0, 1))
            updates.append(time.perf_counter() - t)
        b, u = statistics.median(builds), statistics.median(updates)
        rows.append({"method": method, "build_median_s": b, "update_median_s": u, "build_over_update": b / u})
        log(f"{method}: build_material {b * 1e3:.1f} ms, update_bands {u * 1e3:.1f} ms  (x{b / u:.1f})")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller image, 1 round (smoke run)")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", default="",
                    help="comma list of substrings: time only configurations whose label contains one "
                         "(the Principled baseline is always timed; for quick comparisons, not saved "
                         "unless --save)")
    ap.add_argument("--save", action="store_true", help="with --only: still write the results")
    ap.add_argument("--compare", default="", metavar="REV",
                    help="part 4: time the SVM groups of git revision REV against the current ones in "
                         "the same process (saved under 'compare')")
    ap.add_argument("--parts", default="sky,render,update",
                    help="comma list of sky, render, update, floor; parts not run keep their previous results")
    args = ap.parse_args(argv)
    if args.quick:
        args.res, args.rounds = 48, 1
    cmd = "benchmarks/bench_shaders.py " + " ".join(argv if argv is not None else sys.argv[1:])
    parts = set(args.parts.split(","))
    prev = {}
    if (RESULTS / "bench_shaders.json").is_file():
        prev = json.loads((RESULTS / "bench_shaders.json").read_text())
    out = dict(prev)
    if "sky" in parts:
        log("part 2: sky-term approximation error (numpy)")
        sky = sky_error()
        worst = max(abs(x) for r in sky for x in r["rel_error"])
        log(f"sky: worst relative error of E_sky q(mu) x AO vs the exact visible-sky integral: {worst:.3f}")
        for r in sky:
            if r["view_zenith_deg"] == 30.0:
                log(f"  {r['material']:12s} slope {r['slope_deg']:4.0f} deg: rel err "
                    + " ".join(f"{x:+.3f}" for x in r["rel_error"]))
        out.update(sky_error=sky, sky_worst_rel_error=worst, sky_command=cmd)
    import bpy
    out.update({"benchmark": "bench_shaders",
                "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                            "threads": int(os.environ.get("SSMC_BENCH_THREADS", "2")),
                            "blender": bpy.app.version_string, "python": sys.version.split()[0]}})
    if "render" in parts:
        log(f"part 1: render time, {args.res}x{args.res} px, {args.samples} spp, {args.rounds} rounds")
        only = [x for x in args.only.split(",") if x]
        rows = bench_render(args.res, args.samples, args.rounds, only)
        if only and not args.save:
            log("--only: results not written")
            return 0
        out.update(command=cmd, date_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), render=rows,
                   scene={"terrain": "256x256 vertices synthetic", "resolution": args.res, "samples": args.samples,
                          "rounds": args.rounds, "sun_zenith_deg": SUN_ZENITH, "material": FULL, "bands": BANDS})
    if args.compare:
        log(f"part 4: SVM groups at {args.compare} vs now, {args.res}x{args.res} px, {args.samples} spp")
        out.update(compare=bench_compare(args.compare, args.res, args.samples, args.rounds),
                   compare_rev=args.compare, compare_command=cmd)
    if "floor" in parts:
        log(f"part 5: the table lookup's cost floor, {args.res}x{args.res} px, {args.samples} spp")
        out.update(floor=bench_floor(args.res, args.samples, args.rounds), floor_command=cmd)
    if "update" in parts:
        log("part 3: per-pass update cost")
        out.update(update=bench_update(), update_command=cmd)
    rows = out.get("render", [])
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_results(RESULTS / "bench_shaders.json", out)
    try:
        if not rows:
            raise ImportError
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(9, 5))
        labels = [r["config"] for r in rows]
        ratios = [r["ratio_to_principled"] for r in rows]
        ax.barh(labels, ratios, color=["0.5" if "SSMC" not in l else ("C1" if "OSL" in l else "C0") for l in labels])
        ax.axvline(1.0, color="k", lw=0.8)
        ax.axvline(0.9, color="k", lw=0.8, ls=":")
        ax.set_xlabel("render time / Principled BSDF (same run)")
        ax.set_title(f"SSMC shaders, {bpy.app.version_string}\n{out.get('command', cmd)}", fontsize=8)
        ax.invert_yaxis()
        fig.tight_layout()
        write_png(RESULTS / "bench_shaders.png", fig, dpi=110)
    except ImportError:
        log("matplotlib not available: no chart")
    log(f"wrote {RESULTS / 'bench_shaders.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

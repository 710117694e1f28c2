"""Real-time material against the Cycles physics material, side by side (issue #17), and the
Eq. 4.3-1 chart.

Part 1 -- one image per entry class: a smooth UV sphere (radius 1) under an orthographic camera
looking down -Z, one Sun lamp (strength 1, angle 0) at SUN_ZENITH deg from the view in the XZ plane,
black world, direct light only (bounces 0), so each pixel is noise-free radiance per unit sun
irradiance. Rendered twice with Cycles: the SSMC material (blender.materials.build_material, the
Hapke-Shepard physics, RGB = red, green, blue bands) and the same material's real-time Principled
BSDF (blender.realtime.cycles_renders_realtime). Measured over the sphere's pixels whose normal
sees both sun and camera (mu0, mu > 0.05): the relative RMS difference and the relative bias of
real-time against physics per channel, and, as a check of the core's Principled model
(core.shading.realtime.principled_r) against Blender's Principled BSDF, the same numbers between the
rendered Principled and the model evaluated at each pixel's normal. The image: physics | real-time |
difference (real-time - physics, red = brighter, blue = darker, full scale +-50 % of the physics
mean), written as PNG per class.

Part 2 -- the Eq. 4.3-1 chart: max |cos(theta)^zeta - exp(-0.34 zeta tan theta)| over theta per
zeta, the largest theta up to which the two agree within 5 %, and the best coefficient per zeta.

Usage: .venv/bin/python benchmarks/bench_realtime.py [--size 96]
Writes benchmarks/results/bench_realtime.json, bench_realtime.png (Eq. 4.3-1 chart) and
bench_realtime_<class>.png (+ the command line in the JSON).
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"
SUN_ZENITH = 45.0
MIN_COS = 0.05


def log(msg):
    print(msg, flush=True)


def one_per_class(lib):
    """The lowest code of each class, plus the synthetic glint (903) and backscatterer (902)."""
    seen, out = set(), []
    for e in sorted(lib, key=lambda e: e.code):
        if e.klass not in seen and e.code != 904:
            seen.add(e.klass)
            out.append(e)
    out += [lib.get(c) for c in (902, 903) if c in lib and lib.get(c) not in out]
    return out


def build_scene(size):
    import bpy
    from ssmc_addon.blender import compat
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_uv_sphere_add(segments=128, ring_count=64, radius=1.0, location=(0, 0, 0))
    ob = bpy.context.active_object
    for p in ob.data.polygons:
        p.use_smooth = True
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 2.0
    cam = bpy.data.objects.new("cam", cam_data)
    cam.location = (0.0, 0.0, 10.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    light = bpy.data.lights.new("sun", "SUN")
    light.energy, light.angle = 1.0, 0.0
    sun = bpy.data.objects.new("sun", light)
    z = math.radians(SUN_ZENITH)
    sun.rotation_euler = (0.0, z, 0.0)            # local -Z rotated about Y: towards (sin z, 0, cos z)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("black")
    wt = compat.set_material_use_nodes(world)
    bg = wt.nodes.get("Background") or wt.nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    r = scene.render
    r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage = "CYCLES", size, size, 100
    r.threads_mode, r.threads = "FIXED", 2
    c = scene.cycles
    c.device, c.samples, c.use_adaptive_sampling, c.use_denoising = "CPU", 4, False, False
    c.max_bounces = c.diffuse_bounces = c.glossy_bounces = 0
    c.light_sampling_threshold = 0.0
    c.filter_width = 0.01
    scene.view_settings.view_transform = "Standard"
    return ob, np.array([math.sin(z), 0.0, math.cos(z)])


def pixel_normals(size):
    """Sphere normals at the pixel centres (rows from the bottom, as render_pixels), mask inside."""
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    X, Y = np.meshgrid(c, c)
    rr = X * X + Y * Y
    inside = rr < 0.97                 # away from the silhouette (the tessellated rim)
    N = np.stack([X, Y, np.sqrt(np.clip(1 - rr, 0, 1))], axis=-1)
    return N, inside


def rel(a, b, m):
    d = a[m] - b[m]
    return (np.sqrt(np.mean(d * d, axis=0)) / np.sqrt(np.mean(b[m] ** 2, axis=0))).tolist(), \
        (np.mean(d, axis=0) / np.mean(b[m], axis=0)).tolist()


def compare(entries, size):
    import bpy
    from ssmc_addon.blender import materials, realtime, shader_scenes
    from ssmc_addon.core.shading import realtime as core_rt
    from ssmc_addon.core.sensing import sensor
    from ssmc_addon.core.physics.geometry import geometry_from_vectors
    ob, to_sun = build_scene(size)
    N, inside = pixel_normals(size)
    view = np.array([0.0, 0.0, 1.0])
    geom = geometry_from_vectors(N, np.broadcast_to(to_sun, N.shape), np.broadcast_to(view, N.shape))
    ok = inside & (np.asarray(geom.mu0) > MIN_COS) & (np.asarray(geom.mu) > MIN_COS)
    rgb = sensor.to_bandset(list(reversed(sensor.preset_specs("rgb"))))      # red, green, blue
    out = []
    for k, entry in enumerate(entries):
        log(f"[{k + 1}/{len(entries)}] {entry.code} {entry.name} ({entry.klass})")
        mat = materials.ensure_ssmc_material(entry.code, entry)
        params = entry.params(rgb)
        materials.build_material(mat, params, {"j": (1.0, 1.0, 1.0), "wavelength_um": tuple(rgb.centers_um)},
                                 tuple(to_sun))
        ob.data.materials.clear()
        ob.data.materials.append(mat)
        t = time.perf_counter()
        phys = shader_scenes.render_pixels()[..., :3].astype(np.float64)
        t_phys = time.perf_counter() - t
        with realtime.cycles_renders_realtime(mat):
            t = time.perf_counter()
            rt_img = shader_scenes.render_pixels()[..., :3].astype(np.float64)
            t_rt = time.perf_counter() - t
        st = realtime.read_state(mat)
        model = core_rt.principled_r(np.array(st["base_color"]), np.full(3, st["specular_ior_level"]),
                                     st["roughness"], st["ior"], geom)
        hs = core_rt.hapke_r(params, geom)
        rms, bias = rel(rt_img, phys, ok)
        rms_m, bias_m = rel(rt_img, model, ok)
        rms_c, _ = rel(phys, hs, ok)
        out.append({"code": entry.code, "name": entry.name, "class": entry.klass, "pixels": int(ok.sum()),
                    "realtime_vs_physics": {"rms_rel": rms, "bias_rel": bias},
                    "blender_principled_vs_core_model": {"rms_rel": rms_m, "bias_rel": bias_m},
                    "cycles_physics_vs_core_hapke": {"rms_rel": rms_c},
                    "principled": {k2: st[k2] for k2 in ("base_color", "roughness", "ior", "specular_ior_level")},
                    "core_fit_errors": st["errors"], "render_s": {"physics": t_phys, "realtime": t_rt}})
        log(f"    real-time vs physics: rms {np.round(np.array(rms) * 100, 1)} %, bias {np.round(np.array(bias) * 100, 1)} %;"
            f" Blender Principled vs core model: rms {np.round(np.array(rms_m) * 100, 1)} %")
        write_image(RESULTS / f"bench_realtime_{entry.klass}_{entry.code}.png", phys, rt_img, ok, entry, rms)
    return out


def write_image(path, phys, rt_img, ok, entry, rms):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scale = max(np.percentile(phys[ok], 99.5), np.percentile(rt_img[ok], 99.5), 1e-12)
    diff = (rt_img - phys).mean(axis=-1) / max(phys[ok].mean(), 1e-12)
    diff = np.where(ok, diff, np.nan)
    fig, ax = plt.subplots(1, 3, figsize=(9, 3.3))
    for a, img, title in ((ax[0], phys, "Cycles: SSMC physics"), (ax[1], rt_img, "Cycles: real-time Principled")):
        a.imshow(np.clip(img / scale, 0, 1) ** (1 / 2.2), origin="lower")
        a.set_title(title, fontsize=9)
    im = ax[2].imshow(diff, origin="lower", cmap="RdBu_r", vmin=-0.5, vmax=0.5)
    ax[2].set_title(f"(rt - phys) / mean(phys)\nrms {100 * np.mean(rms):.0f} % (mean of R, G, B)", fontsize=9)
    fig.colorbar(im, ax=ax[2], fraction=0.046)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(f"SSMC {entry.code} {entry.name} ({entry.klass}); sun {SUN_ZENITH:g} deg from the view", fontsize=10)
    fig.tight_layout()
    write_png(path, fig, dpi=90)
    plt.close(fig)


def eq431_chart(path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ssmc_addon.core.shading import realtime as core_rt
    c = core_rt.eq431_claim(0.05)
    z = np.array(c["zetas"])
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.6))
    ax[0].semilogx(z, c["max_diff"], label="0.34 (Eq. 4.3-1)")
    ax[0].semilogx(z, c["best_coeff_max_diff"], label="best coefficient")
    ax[0].axhline(0.05, color="k", ls=":", lw=0.8)
    ax[0].set_xlabel("zeta")
    ax[0].set_ylabel("max |cos^zeta - exp(-c zeta tan)|")
    ax[0].legend(fontsize=8)
    ax[1].loglog(z, np.maximum(c["theta_ok_deg"], 1e-2))
    ax[1].set_xlabel("zeta")
    ax[1].set_ylabel("agree within 5 % for theta up to (deg)")
    ax[2].semilogx(z, c["best_coeff"])
    ax[2].axhline(0.34, color="k", ls=":", lw=0.8)
    ax[2].set_xlabel("zeta")
    ax[2].set_ylabel("best coefficient c")
    th = np.linspace(0, 89.9, 500)
    ins = ax[0].inset_axes([0.55, 0.12, 0.42, 0.4])
    for zz in (1.0, 10.0):
        ins.plot(th, np.cos(np.radians(th)) ** zz, lw=0.8)
        ins.plot(th, np.exp(-0.34 * zz * np.tan(np.radians(th))), "--", lw=0.8)
    ins.set_xticks([0, 45, 90])
    ins.tick_params(labelsize=6)
    ins.set_title("zeta 1, 10: cos^z (solid), exp (dashed)", fontsize=6)
    fig.suptitle("Eq. 4.3-1: [cos theta]^zeta against exp(-0.34 zeta tan theta)", fontsize=10)
    fig.tight_layout()
    write_png(path, fig, dpi=90)
    plt.close(fig)
    return {k: c[k] for k in ("zeta_range", "tol")} | {"zeta_range_7pct": core_rt.eq431_claim(0.07)["zeta_range"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=96, help="image size in pixels (square)")
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    import bpy
    from ssmc_addon.core.materials.library import load_library
    bpy.ops.wm.read_factory_settings(use_empty=True)
    lib = load_library(include_bundled=True, env=False)
    res = {"command": "python benchmarks/bench_realtime.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "blender": bpy.app.version_string, "size": args.size, "sun_zenith_deg": SUN_ZENITH,
           "entries": compare(one_per_class(lib), args.size),
           "eq431": eq431_chart(RESULTS / "bench_realtime.png")}
    write_results(RESULTS / "bench_realtime.json", res)
    log(f"wrote {RESULTS / 'bench_realtime.json'}")


if __name__ == "__main__":
    main()

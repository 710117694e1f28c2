"""File > Import > SSMC Measurements: fit Hapke-Shepard parameters to a measurement CSV, show the
fit figure in an Image Editor, then "Add to library" (thin over core.fit.fitting / core.fit.fit_report).

- `import_scene.ssmc_measurements`: a file dialog with the fit settings (core.fit.fitting.FitSettings)
  and the new entry's code, name and class; reads and validates the file before anything is made,
  fits with progress (`wm.progress_*` and the status bar, one step per start), writes the JSON
  report and the PNG figure (atomically) to the output folder (default: Blender's session temp
  folder), loads the figure as the image "SSMC Fit" (reused, never ".001"; packed into the
  .blend) and shows it in an Image Editor. The fit's entry (a plain schema-v1 dict) is kept on the
  scene as `scene["ssmc_fit"]` (JSON), so it survives saving and undo.
- `ssmc.fit_add_to_library`: writes that entry with `core.materials.library.write_entry` (validated,
  atomic, never overwriting an existing code unless asked) into a library folder (default: the
  first folder of SSMC_LIBRARY_PATH, else `<Blender user datafiles>/ssmc/materials_library`), and
  adds the folder to the scene's SSMC library paths when that setting exists.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..core.physics import hfunc, paramspec
from ..core.materials import library_schema
from ..errors import SSMCInputError
from .progress import operator_progress

IMAGE_NAME = "SSMC Fit"
SCENE_KEY = "ssmc_fit"

_H_ITEMS = [(m, *hfunc.H_CHOICES[m]) for m in hfunc.H_CHOICES]   # declared in core.physics.hfunc
# phase functions as declared in core.physics.paramspec (module level: bpy evaluates the annotations)
_PHASE_ITEMS = [(c, *paramspec.spec("phase").choice_docs[c]) for c in paramspec.choices("phase")]
_PHASE_DEFAULT = paramspec.spec("phase").default
_CLASS_ITEMS = [(c, c.capitalize(), "") for c in library_schema.CLASSES]   # declared in core.materials.library_schema


def default_library_dir() -> str:
    env = os.environ.get("SSMC_LIBRARY_PATH", "")
    for p in env.split(os.pathsep):
        if p.strip() and Path(p).is_dir():
            return p
    base = bpy.utils.user_resource('DATAFILES', path="ssmc")
    return str(Path(base) / "materials_library")


def _settings(op):
    from ..core.fit.fit_model import FitSettings
    return FitSettings(h_function=op.h_function, phase=op.phase, b0=op.b0_mode,
                       fit_theta_bar=op.fit_theta_bar, specular=op.specular,
                       azimuth_offset=op.azimuth_offset, loss=op.loss, n_starts=op.n_starts,
                       seed=op.seed, use_sigma=op.use_sigma, outliers=op.outliers,
                       outlier_threshold=op.outlier_threshold).validate()


def run_fit(filepath, settings, *, code, name, klass, out_dir, progress=None):
    """Read, fit and write report + figure; returns (result, entry dict or None, report, figure).
    Raises SSMCInputError for bad input (nothing written)."""
    from ..core.fit import fit_report
    from ..core.fit.fitting import fit
    from ..core.materials.library import entry_filename
    from ..core.fit.measurements import read_measurements

    meas = read_measurements(filepath)
    result = fit(meas, settings, progress=progress)
    entry = None
    if result.ok:
        entry = fit_report.library_entry(result, code=code, name=name, klass=klass)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = Path(entry_filename({"code": code, "name": name})).stem
    report = fit_report.write_json(result, out_dir / f"{stem}.fit.json")
    figure = fit_report.write_figure(result, out_dir / f"{stem}.fit.png")
    return result, entry, report, figure


def load_figure(path) -> bpy.types.Image:
    """The figure as the image IMAGE_NAME: one datablock, reloaded on every fit, packed."""
    img = bpy.data.images.get(IMAGE_NAME)
    if img is not None and img.packed_file is not None:
        img.unpack(method="REMOVE")
    if img is None:
        img = bpy.data.images.load(str(path), check_existing=False)
        img.name = IMAGE_NAME
    else:
        img.filepath = str(path)
        img.reload()
    img.pack()
    return img


def show_image(context, img) -> str | None:
    """Show `img` in an Image Editor: an open one, else a new window. None without a UI."""
    wm = context.window_manager
    for win in wm.windows:
        screen = win.screen
        for area in (screen.areas if screen else ()):
            if area.type == 'IMAGE_EDITOR':
                area.spaces.active.image = img
                area.tag_redraw()
                return "image editor"
    if context.window is None or bpy.app.background:
        return None
    n = len(wm.windows)
    try:
        bpy.ops.wm.window_new()
    except RuntimeError:
        return None
    if len(wm.windows) <= n:
        return None
    win = wm.windows[-1]
    area = max(win.screen.areas, key=lambda a: a.width * a.height)
    area.type = 'IMAGE_EDITOR'
    area.spaces.active.image = img
    return "new window"


class SSMC_OT_import_measurements(bpy.types.Operator, ImportHelper):
    """Fit Hapke-Shepard parameters to a measurement CSV (reflectance factor, radiance factor, BRDF or radiance); show the fit and keep the entry for "Add to library\""""
    bl_idname = "import_scene.ssmc_measurements"
    bl_label = "Import SSMC Measurements"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".csv"
    filter_glob: StringProperty(default="*.csv;*.txt", options={"HIDDEN"})

    code: IntProperty(name="SSMC Code", default=1000, min=1, max=32767,
                      description="Code of the library entry the fit becomes")
    entry_name: StringProperty(name="Name", default="",
                               description="Name of the entry (default: the file name)")
    klass: EnumProperty(name="Class", items=_CLASS_ITEMS, default="soil")
    h_function: EnumProperty(name="H-function", items=_H_ITEMS, default="exact")
    phase: EnumProperty(name="Phase Function", default=_PHASE_DEFAULT, items=_PHASE_ITEMS)
    b0_mode: EnumProperty(name="b0", default="shared",
                          items=[("shared", "Fitted, shared", "One opposition amplitude for all bands"),
                                 ("per_band", "Fitted per band", "One b0 per band"),
                                 ("paper", "Paper exp(-w/2)", "Not fitted: b0 = exp(-w/2)")])
    fit_theta_bar: BoolProperty(name="Fit Roughness", default=False,
                                description="Fit Hapke 1984 mean slope angle theta-bar (degrees)")
    specular: BoolProperty(name="Fit Specular", default=False,
                           description="Fit the Shepard specular term (n, s)")
    azimuth_offset: BoolProperty(name="Fit Azimuth Offset", default=False,
                                 description="Fit an offset (degrees) added to every azimuth "
                                             "(instrument or sample alignment)")
    loss: EnumProperty(name="Loss", default="linear",
                       items=[("linear", "Least squares", ""),
                              ("soft_l1", "Soft L1 (robust)", "Less weight for large residuals"),
                              ("huber", "Huber (robust)", ""), ("cauchy", "Cauchy (robust)", "")])
    n_starts: IntProperty(name="Starts", default=8, min=1, max=64,
                          description="Latin-hypercube starts; the best is kept and the others "
                                      "compared (non-unique optimum)")
    seed: IntProperty(name="Seed", default=0, min=0, description="Seed of the starts (reproducible)")
    use_sigma: BoolProperty(name="Use Sigma", default=True,
                            description="Weight by the file's sigma columns when present")
    outliers: EnumProperty(name="Outliers", default="flag",
                           items=[("flag", "Flag", "Report outliers, keep them in the fit"),
                                  ("drop", "Drop and refit", "Leave outliers out and fit again")])
    outlier_threshold: FloatProperty(name="Outlier Threshold", default=5.0, min=1.0, soft_max=20.0,
                                     description="Robust z-score (1.4826 MAD) beyond which a value is an outlier")
    output_dir: StringProperty(name="Report Folder", subtype="DIR_PATH", default="",
                               description="Where the JSON report and PNG figure go "
                                           "(default: Blender's session temporary folder)")

    def draw(self, context):
        col = self.layout.column()
        box = col.box()
        box.label(text="Library entry")
        box.prop(self, "code")
        box.prop(self, "entry_name")
        box.prop(self, "klass")
        box = col.box()
        box.label(text="Fit settings")
        for p in ("h_function", "phase", "b0_mode", "fit_theta_bar", "specular", "azimuth_offset",
                  "loss", "n_starts", "seed", "use_sigma", "outliers", "outlier_threshold"):
            box.prop(self, p)
        col.prop(self, "output_dir")

    def execute(self, context):
        t0 = time.perf_counter()
        name = self.entry_name or Path(self.filepath).stem
        out_dir = bpy.path.abspath(self.output_dir) if self.output_dir else str(Path(bpy.app.tempdir or "/tmp") / "ssmc_fit")
        try:
            settings = _settings(self)
            with operator_progress(context, "SSMC fit") as progress:
                result, entry, report, figure = run_fit(
                    bpy.path.abspath(self.filepath), settings, code=self.code, name=name,
                    klass=self.klass, out_dir=out_dir, progress=progress)
        except SSMCInputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except OSError as exc:
            self.report({"ERROR"}, f"{out_dir}: cannot write the fit report/figure: {exc}")
            return {"CANCELLED"}
        img = load_figure(figure)
        where = show_image(context, img)
        context.scene[SCENE_KEY] = json.dumps({
            "ok": bool(result.ok), "entry": entry, "report": str(report), "figure": str(figure),
            "source": result.source, "rmse_reff": result.rmse})
        warnings = [d for d in result.diagnostics if d.severity != "info"]
        for d in warnings[:6]:
            self.report({"WARNING"}, d.message)
        if not result.ok:
            self.report({"WARNING"}, "SSMC fit FAILED: it cannot be added to the library "
                                     f"(report: {report})")
            return {"FINISHED"}
        self.report({"INFO"},
                    f"SSMC fit of {Path(self.filepath).name}: RMSE {result.rmse:.4g} REFF "
                    f"(Lambertian {result.lambertian['rmse']:.4g}), {len(warnings)} warning(s), "
                    f"{time.perf_counter() - t0:.1f} s; figure '{img.name}'"
                    + (f" in the {where}" if where else "") + f"; report {report}. "
                    "Use SSMC: Add Fit to Library to keep it.")
        return {"FINISHED"}


def stored_fit(scene) -> dict | None:
    raw = scene.get(SCENE_KEY) if scene is not None else None
    if not raw:
        return None
    try:
        return json.loads(raw)
    except (TypeError, ValueError):
        return None


class SSMC_OT_fit_add_to_library(bpy.types.Operator):
    """Write the last SSMC fit of this scene into a library folder as a validated entry"""
    bl_idname = "ssmc.fit_add_to_library"
    bl_label = "SSMC: Add Fit to Library"
    bl_options = {"REGISTER", "UNDO"}   # the scene's library paths change (the entry file stays written)

    code: IntProperty(name="SSMC Code", default=0, min=0, max=32767,
                      description="Code of the entry (0 = the one chosen at import)")
    entry_name: StringProperty(name="Name", default="", description="Name (empty = the one chosen at import)")
    library_dir: StringProperty(name="Library Folder", subtype="DIR_PATH", default="",
                                description="Folder of a user SSMC library (default: SSMC_LIBRARY_PATH "
                                            "or <user datafiles>/ssmc/materials_library)")
    overwrite: BoolProperty(name="Overwrite", default=False,
                            description="Replace an existing entry with the same code in that folder")

    @classmethod
    def poll(cls, context):
        fit = stored_fit(context.scene)
        if not (fit and fit.get("ok") and fit.get("entry")):
            cls.poll_message_set("Import SSMC measurements (a successful fit) first")
            return False
        return True

    def invoke(self, context, event):
        fit = stored_fit(context.scene)
        if fit and fit.get("entry"):
            self.code = self.code or fit["entry"]["code"]
            self.entry_name = self.entry_name or fit["entry"]["name"]
        if not self.library_dir:
            self.library_dir = default_library_dir()
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        from ..cli.cmd_fit import check_code_free
        from ..core.materials.library import write_entry
        fit = stored_fit(context.scene)
        if not (fit and fit.get("ok") and fit.get("entry")):
            self.report({"ERROR"}, "no successful SSMC fit in this scene: import measurements first")
            return {"CANCELLED"}
        entry = dict(fit["entry"])
        if self.code:
            entry["code"] = int(self.code)
        if self.entry_name:
            entry["name"] = self.entry_name
        target = Path(bpy.path.abspath(self.library_dir or default_library_dir()))
        try:
            check_code_free(entry["code"], overwrite=self.overwrite, target=target)
            target.mkdir(parents=True, exist_ok=True)
            path = write_entry(entry, target, overwrite=self.overwrite)
        except SSMCInputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except OSError as exc:
            self.report({"ERROR"}, f"{target}: cannot write the library entry: {exc}")
            return {"CANCELLED"}
        settings = getattr(context.scene, "ssmc", None)
        note = ""
        if settings is not None and hasattr(settings, "library_paths"):
            paths = [p.strip() for p in (settings.library_paths or "").split(";") if p.strip()]
            if str(target) not in [bpy.path.abspath(p) for p in paths]:
                settings.library_paths = ";".join(paths + [str(target)])
                note = "; folder added to the scene's library paths"
        else:
            note = f"; add {target} to SSMC_LIBRARY_PATH to use it"
        self.report({"INFO"}, f"SSMC entry {entry['code']} '{entry['name']}' written to {path}{note}")
        return {"FINISHED"}


def _menu(self, context):
    self.layout.operator(SSMC_OT_import_measurements.bl_idname,
                         text="SSMC Measurements (fit to library entry)")
    self.layout.operator(SSMC_OT_fit_add_to_library.bl_idname, text="SSMC: Add Fit to Library")


CLASSES = (SSMC_OT_import_measurements, SSMC_OT_fit_add_to_library)


def register_extra():
    bpy.types.TOPBAR_MT_file_import.append(_menu)


def unregister_extra():
    bpy.types.TOPBAR_MT_file_import.remove(_menu)

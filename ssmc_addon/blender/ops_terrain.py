"""File > Import > SSMC Terrain: a DEM (GeoTIFF, .asc, .npz, 16-bit PNG) plus an optional SSMC
class map -> a georeferenced terrain mesh (`blender.terrain.build_terrain`).

The operator reads and validates everything before it creates anything, shows progress
(`wm.progress_begin/update/end` and the status bar), supports undo, and reports what it built (or
exactly what was wrong with which file) in the info area. The same import from the command line:
`python -m ssmc_addon import-terrain` (ssmc_addon/cli/cmd_terrain.py).
"""
from __future__ import annotations

import json
import time

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..errors import SSMCInputError
from .progress import operator_progress


def import_terrain(context, filepath, *, classmap_path="", nodata="hole", target_gsd_m=0.0,
                   z_scale=1.0, z_offset_m=0.0, pixel_size_m=0.0, name="", smooth=True,
                   check_codes=True, crs="", progress=None):
    """Read, validate and build; returns (object, stats, dem). Raises SSMCInputError."""
    from pathlib import Path

    from ..core.terrain import dem as D
    from .terrain import build_terrain

    t0 = time.perf_counter()
    opts = dict(nodata=nodata, z_scale=z_scale, z_offset_m=z_offset_m)
    if Path(filepath).suffix.lower() == ".png":
        opts["pixel_size_m"] = pixel_size_m if pixel_size_m > 0 else None
    if crs.strip():
        opts["crs"] = crs.strip()
    if progress:
        progress(0.0, f"reading {Path(filepath).name}")
    dem = D.read_dem(bpy.path.abspath(filepath), **opts)
    t_read = time.perf_counter() - t0
    known = "library" if check_codes else None
    cm = None
    if classmap_path:
        if progress:
            progress(0.05, f"reading class map {Path(classmap_path).name}")
        cm = D.read_classmap(bpy.path.abspath(classmap_path), dem, known_codes=known)

    def sub(frac, msg):
        if progress:
            progress(0.1 + 0.9 * frac, msg)

    stats = {}
    obj = build_terrain(dem, cm, name=name or Path(filepath).stem,
                        target_gsd_m=target_gsd_m if target_gsd_m > 0 else None, progress=sub,
                        known_codes=known, smooth=smooth, collection=context.collection,
                        stats=stats)
    stats["read"] = t_read
    stats["total_with_read"] = time.perf_counter() - t0
    return obj, stats, dem


class SSMC_OT_import_terrain(bpy.types.Operator, ImportHelper):
    """Import a DEM (and an optional SSMC class map) as a georeferenced terrain mesh in metres"""
    bl_idname = "import_scene.ssmc_terrain"
    bl_label = "Import SSMC Terrain"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ""
    filter_glob: StringProperty(default="*.tif;*.tiff;*.asc;*.npz;*.png", options={"HIDDEN"})
    classmap_path: StringProperty(
        name="Class Map", subtype="FILE_PATH", default="",
        description="Optional raster of SSMC codes on the DEM grid (GeoTIFF, .asc, .npz 'codes', PNG); "
                    "georeferenced maps on another grid or CRS are resampled by nearest neighbour "
                    "(through PROJ)")
    nodata: EnumProperty(
        name="No Data", default="hole",
        items=[("hole", "Holes", "Leave nodata samples out of the mesh"),
               ("fill", "Fill", "Fill nodata from the nearest valid sample"),
               ("error", "Error", "Refuse a DEM with nodata")])
    target_gsd_m: FloatProperty(
        name="Target GSD", default=0.0, min=0.0, soft_max=1000.0, unit="LENGTH",
        description="Decimate to this ground sample distance in metres (0 = full resolution)")
    z_scale: FloatProperty(
        name="Z Scale", default=1.0, soft_min=0.0001, soft_max=1000.0,
        description="Elevation (m) = Z Offset + Z Scale x sample (metres per DN for PNG; "
                    "0.3048 for elevations in feet)")
    z_offset_m: FloatProperty(name="Z Offset", default=0.0, unit="LENGTH",
                              description="Added to every elevation, metres")
    pixel_size_m: FloatProperty(
        name="PNG Pixel Size", default=0.0, min=0.0, unit="LENGTH",
        description="Sample spacing of a PNG heightmap in metres (required for PNG; other formats "
                    "carry their own georeference)")
    crs: StringProperty(
        name="CRS", default="",
        description="State the DEM's CRS when the file does not (GeoTIFF without GeoKeys, .asc "
                    "without .prj): EPSG:4326 for lon/lat degrees, LOCAL for metres; empty = "
                    "from the file")
    smooth: BoolProperty(name="Smooth Shading", default=True,
                         description="Interpolate vertex normals (off: one flat normal per face)")
    check_codes: BoolProperty(name="Check Codes", default=True,
                              description="Refuse class-map codes missing from the SSMC library")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "classmap_path")
        col.prop(self, "nodata")
        col.prop(self, "target_gsd_m")
        col.prop(self, "z_scale")
        col.prop(self, "z_offset_m")
        col.prop(self, "pixel_size_m")
        col.prop(self, "crs")
        col.prop(self, "smooth")
        col.prop(self, "check_codes")

    def execute(self, context):
        try:
            with operator_progress(context, "SSMC terrain") as progress:
                obj, stats, dem = import_terrain(
                    context, self.filepath, classmap_path=self.classmap_path, nodata=self.nodata,
                    target_gsd_m=self.target_gsd_m, z_scale=self.z_scale, z_offset_m=self.z_offset_m,
                    pixel_size_m=self.pixel_size_m, smooth=self.smooth, check_codes=self.check_codes,
                    crs=self.crs, progress=progress)
        except SSMCInputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for o in list(context.view_layer.objects):
            if o is not None:      # (a base of a just-removed temporary object may linger)
                o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        codes = obj.data.materials
        extra = ""
        if dem.geographic:
            extra = (f"; lon/lat -> local transverse Mercator (max scale error "
                     f"{dem.georef['projection_max_scale_error']:.1e})")
        if dem.georef.get("warning"):
            self.report({"WARNING"}, f"{dem.source}: {dem.georef['warning']}")
        from ..core.terrain.dem import classmap_notes  # a CRS assumed, or a resampling with its coverage
        for line in classmap_notes(json.loads(obj["ssmc_georef"]).get("classmap")):
            self.report({"WARNING"} if line.startswith("warning") else {"INFO"}, line)
        self.report({"INFO"},
                    f"SSMC terrain '{obj.name}': {stats['vertices']} vertices, {stats['faces']} faces"
                    f" (decimation {stats['decimation'][0]} x {stats['decimation'][1]}), {len(codes)} SSMC code(s), "
                    f"{stats['total_with_read']:.2f} s{extra}")
        return {"FINISHED"}


def _menu(self, context):
    self.layout.operator(SSMC_OT_import_terrain.bl_idname,
                         text="SSMC Terrain (DEM + class map)")


CLASSES = (SSMC_OT_import_terrain,)


def register_extra():
    bpy.types.TOPBAR_MT_file_import.append(_menu)


def unregister_extra():
    bpy.types.TOPBAR_MT_file_import.remove(_menu)

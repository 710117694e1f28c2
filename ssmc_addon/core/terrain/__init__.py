"""Core subpackage `terrain`: elevation models and class maps: DEM assembly, raster codecs,
georeferencing and projection, tiled DEM mosaics, sky-view factor.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

"""Core subpackage `files`: files in and out: package paths, atomic writes and run folders, bounded
text reading, render outputs (EXR, render.json, PNG), Cloud-Optimised GeoTIFF / ENVI, STAC items.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

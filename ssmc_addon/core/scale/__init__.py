"""Core subpackage `scale`: scale-out on Dask: tiled renders and tiled classification.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

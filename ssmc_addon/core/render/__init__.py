"""Core subpackage `render`: the render method and plan: scene file, render plan, method choice, the
deferred and raster methods, band arithmetic, accuracy estimate, Pareto and failure maps.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

"""Core subpackage `shading`: shaders and real-time materials: the shading program, its parameters
and baked tables, sensor-view LUTs, the paper's Section 4 mapping and its rung.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

"""Core subpackage `sensing`: sensors and real images: band presets, spectral responses, sensor
noise, sensor products in, atmosphere, topographic correction.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

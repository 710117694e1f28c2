"""Core subpackage `fit`: the inverse model on measurements: goniometer measurements, the fit and
its diagnostics, reports, entries learned from an image's training areas.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

"""Core subpackage `classification`: per-pixel classification: the model, what it accepts, goodness
of fit and the unexplained label.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

"""Core subpackage `physics`: the Hapke-Shepard model and its inputs: geometry, H-function,
parameters and their declaration, the equation's terms, spectral bands, solar position,
illumination.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

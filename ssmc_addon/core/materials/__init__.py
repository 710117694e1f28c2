"""Core subpackage `materials`: the SSMC materials library: entries, schema, importers of spectra,
browser previews.

Grouped by tools/regroup_core.py; the layout is in docs/architecture.md ("Core layout").
"""

"""The smallest valid render scene as TOML text (a flat plane of SSMC code 4, sun from azimuth 135
deg at 50 deg elevation, 8 x 8 px, everything else the defaults), indented as written in a test:
the bad-input tests (tests/core/test_bad_inputs_render.py, tests/core/test_render_cli_errors.py)
change or add one key of it."""
from __future__ import annotations

GOOD = """
    [terrain]
    default_code = 4
    [sun]
    azimuth_deg = 135.0
    elevation_deg = 50.0
    [camera]
    resolution = [8, 8]
"""

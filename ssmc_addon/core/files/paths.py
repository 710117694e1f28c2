"""Locations of the data that ships with the extension (same layout in the repo and in the zip)."""
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent.parent.parent      # ssmc_addon/
ROOT_DIR = PACKAGE_DIR.parent                              # repo root == extension root
NODES_DIR = ROOT_DIR / "nodes"                             # OSL sources, node-group declarations
LIBRARY_DIR = ROOT_DIR / "materials_library"               # bundled SSMC library
SCENES_DIR = ROOT_DIR / "scenes"                           # example scenes
DATA_DIR = PACKAGE_DIR / "data"                            # small data tables (solar spectra, ...)

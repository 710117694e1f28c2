#!/usr/bin/env python
"""Write the generated parts of the docs from their declarations, so that they cannot drift.

    .venv/bin/python tools/gen_docs.py            # rewrite docs/cli.md and the table in docs/library.md
    .venv/bin/python tools/gen_docs.py --check    # exit 1 (naming the file) if either differs

- docs/cli.md: every command, option, exit status and example, from the argparse definitions
  (`ssmc_addon.cli.clidocs.markdown`);
- docs/library.md, between the `BEGIN generated` / `END generated` markers: the parameter table
  declared in `ssmc_addon/core/physics/paramspec.py` (`paramspec.markdown_table`).
tests/core/test_structure_clidocs.py and tests/core/test_structure_paramspec.py fail when the
committed files differ from what this writes. Files are written atomically (core.files.atomic).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.cli import clidocs  # noqa: E402
from ssmc_addon.core.physics import paramspec  # noqa: E402
from ssmc_addon.core.files.atomic import atomic_write_text  # noqa: E402

CLI_MD = ROOT / "docs" / "cli.md"
LIBRARY_MD = ROOT / "docs" / "library.md"


def generated() -> dict:
    """path -> the text it should have."""
    lib = paramspec.replace_doc_block(LIBRARY_MD.read_text(encoding="utf-8"), paramspec.markdown_table())
    return {CLI_MD: clidocs.markdown(), LIBRARY_MD: lib}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 if a file differs")
    args = ap.parse_args(argv)
    bad = 0
    for path, text in generated().items():
        old = path.read_text(encoding="utf-8") if path.exists() else None
        if old == text:
            print(f"{path.relative_to(ROOT)}: up to date")
        elif args.check:
            print(f"{path.relative_to(ROOT)}: differs from the generated text (run tools/gen_docs.py)",
                  file=sys.stderr)
            bad = 1
        else:
            atomic_write_text(path, text)
            print(f"{path.relative_to(ROOT)}: written")
    return bad


if __name__ == "__main__":
    sys.exit(main())

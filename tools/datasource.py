"""What the data-deriving tools share (tools/derive_srf.py, tools/extract_spectrl2.py,
tools/extract_astm_g173.py): where a registry package's file lies and its provenance
(distribution, version, sha256 of the file), and the command line that writes the derived text
atomically.

- `package_file(module, relpath)` -> `Source(path, package, version, sha256)`: a file inside an
  installed package, located through importlib's finder (the package is NOT imported, so a data
  file is read, never executed), its distribution's version from its metadata, the sha256 of its
  bytes. SystemExit naming the package when it is not on the path.
- `import_package_file(module, relpath)` -> `(Source, module object)`: the same for a .py file whose
  values are read by importing it (`module`, e.g. "pvlib.spectrum.spectrl2", is imported), with
  SystemExit when the import finds another copy than the located file (two copies on the path).
- `main(argv, *, doc, default_out, make, describe)`: `--out PATH` (default `default_out`), `make()`
  gives the text, written with core.files.atomic.atomic_write_text; prints `wrote PATH (describe(text))`.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.metadata
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Source:
    """A file of an installed registry package and its provenance."""
    path: Path
    package: str          # the distribution's name (as importlib.metadata knows it)
    version: str
    sha256: str           # of the file's bytes


def package_root(module: str) -> Path:
    """The folder of an installed top-level package, located (not imported)."""
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(f"{module} is not on the path (see the tool's doc: pip install --no-deps --target DIR "
                         f"{module}==VERSION, then PYTHONPATH=DIR)")
    return Path(list(spec.submodule_search_locations)[0])


def package_file(module: str, relpath: str, *, distribution: str | None = None) -> Source:
    """`relpath` inside the installed package `module` with its provenance (module doc)."""
    root = package_root(module)
    path = (root / relpath).resolve()
    if not path.is_file():
        raise SystemExit(f"{module}/{relpath}: not a file of the installed {module}")
    dist = distribution or module
    return Source(path=path, package=dist, version=importlib.metadata.version(dist),
                  sha256=hashlib.sha256(path.read_bytes()).hexdigest())


def import_package_file(module: str, relpath: str):
    """`relpath` inside the installed top-level package of `module`, with its provenance, and
    `module` imported from that very file (module doc)."""
    top = module.split(".")[0]
    src = package_file(top, relpath)
    mod = importlib.import_module(module)
    if Path(mod.__file__).resolve() != src.path:
        raise SystemExit(f"{top} imported from {mod.__file__}, located at {src.path}: two copies on the path")
    return src, mod


def main(argv, *, doc: str, default_out: Path, make, describe) -> int:
    """The tools' command line (module doc)."""
    from ssmc_addon.core.files.atomic import atomic_write_text
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--out", type=Path, default=default_out)
    a = ap.parse_args(argv)
    text = make()
    atomic_write_text(a.out, text)
    print(f"wrote {a.out} ({describe(text)})")
    return 0

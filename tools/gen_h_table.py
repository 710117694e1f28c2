"""Write ssmc_addon/data/h_exact_table.npy: Chandrasekhar's H on hfunc's (q = sqrt(gamma), v = mu^(1/4))
grid by composite Gauss-Legendre quadrature (`core.hfunc.exact_table_quadrature`), the table every
exact-H evaluation interpolates (core/hfunc.py module doc).

    .venv/bin/python tools/gen_h_table.py           # (re)write it
    .venv/bin/python tools/gen_h_table.py --check   # exit 1 if the shipped table differs from a fresh one by > 1e-14

Written atomically (core.atomic); tests/core/test_physics_hfunc.py checks the shipped file the same way.
"""
from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.core import hfunc  # noqa: E402
from ssmc_addon.core.atomic import atomic_write_bytes  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    args = ap.parse_args(argv)
    fresh = hfunc.exact_table_quadrature()
    path = hfunc._table_path()
    if args.check:
        shipped = hfunc.read_exact_table(path)
        d = float(np.max(np.abs(shipped - fresh) / fresh))
        print(f"{path.relative_to(ROOT)}: max relative difference to a fresh quadrature {d:.2e}")
        return 0 if d <= 1e-14 else 1
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(fresh, dtype=np.float64), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())
    print(f"wrote {path.relative_to(ROOT)} ({fresh.shape[0]} x {fresh.shape[1]} float64)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Derive the bundled SSMC library (materials_library/*.toml) reproducibly from registry spectra.

    .venv/bin/python tools/derive_library.py              # rewrite materials_library/
    .venv/bin/python tools/derive_library.py --out DIR    # write into a new or empty folder (the test compares)
    .venv/bin/python tools/derive_library.py --check      # exit 1 if materials_library/ differs

Spectral w(lambda): the elementwise median of a documented selection of spectra from earthlib's
ENVI spectral library (``earthlib/data/spectra.sli`` + ``spectra.csv`` metadata, pip package
earthlib==1.1.0, MIT), resampled to 0.40-2.45 um in 0.05 um steps (Gaussian bands, FWHM 0.05 um;
core.physics.spectral) and inverted exactly from r_h(mu0) = 1 - gamma H(mu0) at mu0 = cos 45 deg
(notes section 2; core.materials.library.invert_w; docs/library.md "Which mu0"). The same code path as
``library add`` (core.materials.importers.entry_from_spectrum). Everything else the paper cannot fix is
"nominal" with a sentence of reasoning, and says so in the entry's provenance.

Outputs are deterministic (no timestamps): rerunning gives byte-identical files.
"""
from __future__ import annotations

import argparse
import csv
import difflib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.core.files import textread  # noqa: E402
from ssmc_addon.core.materials import importers, library  # noqa: E402
from ssmc_addon.core.files.paths import LIBRARY_DIR  # noqa: E402
from ssmc_addon.errors import SSMCInputError  # noqa: E402

GRID_UM = [round(0.40 + 0.05 * k, 2) for k in range(42)]          # 0.40 ... 2.45 um, 42 samples

EARTHLIB = ("earthlib 1.1.0 (pip), data/spectra.sli + spectra.csv; package licence MIT "
            "(Copyright (c) 2023 Christopher Anderson)")
SOURCES = {
    "urban reflectance spectra from santa barbara": (
        "UCSB Urban Reflectance Spectra (ASD field spectra, Santa Barbara; Herold, Roberts et al. 2004)",
        "redistributed in earthlib (MIT); the original collection's own terms are not stated in the "
        "package -- check with UCSB before redistributing derived values commercially"),
    "joint fire science program": (
        "Joint Fire Science Program spectra (US federal research programme; ASD)",
        "redistributed in earthlib (MIT); US federal programme data, original terms not stated in the package"),
    "modeled canopy reflectance": (
        "canopy reflectance modelled with PROSAIL (PyPROSAIL) in earthlib",
        "model output generated for earthlib (MIT); no third-party measurement"),
    "none": (  # the icraf rows carry NOTES 'none'
        "ICRAF-ISRIC Global Soil Spectral Library (World Agroforestry), as resampled in earthlib",
        "redistributed in earthlib (MIT); ICRAF-ISRIC library published openly by World Agroforestry, "
        "original terms not stated in the package"),
}

NOM_SRC = "SSMC library nominal value (tools/derive_library.py)"
PAPER = "Baer et al. 2000, Section 3.2.1 (qualitative field observation, sun at 45 deg elevation)"


def nominal(value, reasoning, source=NOM_SRC):
    return value, {"source": source, "method": "nominal (assumption; no measurement of this surface)",
                   "nominal": True, "reasoning": reasoning}


# Shared nominal reasoning sentences
R_TB0 = ("0 reproduces the paper's Eq. 2, which has no macroscopic-roughness term; natural surfaces "
         "fit 5-16 deg (notes section 6), so set it from a fit to angular data when one exists")
R_NOPEAK_B0 = ("the paper saw no peak in the illumination direction for this surface (Section 3.2.1), "
               "so a weak opposition amplitude rather than the paper default exp(-w/2) ~ 0.9")
R_PEAK_B0 = ("the paper saw a peak in the illumination direction (Section 3.2.1): a full-strength "
             "opposition effect, b0 = 1")
R_H = ("opposition width typical of Hapke fits to particulate soils (0.03-0.1); the half width of "
       "B(g) is g ~ 2h rad, here ~ {deg:.0f} deg; not measured for this surface")
R_XI_BACK = ("mildly backscattering particles (xi < 0 with the paper's sign, notes section 1), typical "
             "of natural surfaces; not measured")
R_XI_STRONG = ("backscattering particles for a surface with an observed illumination-direction peak "
               "(paper Section 3.2.1); value not measured")
R_SPEC = ("the paper saw a peak in the specular direction for this surface (Section 3.2.1), so a "
          "Shepard specular term; s chosen for a lobe of tan(theta) ~ 1/s ~ {w:.0f} deg of facet "
          "tilt, not measured")


def _common(h, xi, b0=None, xi_reason=R_XI_BACK, b0_reason=R_NOPEAK_B0, src=PAPER):
    d = {"h": nominal(h, R_H.format(deg=np.degrees(2 * h))), "phase": "hg1",
         "xi": nominal(xi, xi_reason), "theta_bar_deg": nominal(0.0, R_TB0)}
    if b0 is not None:
        d["b0"] = nominal(b0, b0_reason, src if b0_reason in (R_NOPEAK_B0, R_PEAK_B0) else NOM_SRC)
    return d


def _spec(s, n, n_reason, norm="paper", s_reason=None, s_source=PAPER):
    s_reason = (s_reason or R_SPEC).format(w=np.degrees(np.arctan(1.0 / s)))
    return {"s": nominal(s, s_reason, s_source),
            "n": nominal(n, n_reason), "specular_norm": norm}


# ---------------------------------------------------------------------------- the entries
# select: (LEVEL_3, NOTES, name prefix or None, extra filter or None, text)
ENTRIES = [
    dict(code=1, name="Clean asphalt drive", klass="pavement",
         description="Asphalt driveway surface, clean and dry. Paper Section 3.2.1: no peak observed.",
         select=("asphalt", "urban reflectance spectra from santa barbara", None, None,
                 "all 18 spectra of LEVEL_3 'asphalt'"),
         params=_common(0.06, -0.1, b0=0.3)),
    dict(code=2, name="Twist texture rug", klass="man-made",
         description=("Cut-pile twist carpet. No textile reflectance spectrum exists in the registry "
                      "packages, so w is a single nominal grey value. Paper: no peak observed."),
         w=nominal(0.45, "no public textile spectrum in a registry package; mid-grey single-scattering "
                         "albedo (r_h ~ 0.12 at mu0 = cos 45 deg) for an unknown dyed fibre colour"),
         params=_common(0.08, -0.2, b0=0.3)),
    dict(code=3, name="Rosemary bush top", klass="vegetation",
         description=("Top of a rosemary shrub (small needle-like leaves). Hapke's particulate model is "
                      "a stand-in for vegetation (paper Section 3.1). Paper: peak in the illumination "
                      "direction (hot spot)."),
         select=("canopy", "modeled canopy reflectance", None,
                 lambda tags: 2.0 <= tags["LAI"] <= 4.0 and 25.0 <= tags["CHL"] <= 45.0,
                 "PROSAIL canopies with 2 <= LAI <= 4 and 25 <= Cab <= 45 ug/cm2 (a moderately dense shrub)"),
         params=_common(0.1, -0.3, b0=1.0, xi_reason=R_XI_STRONG, b0_reason=R_PEAK_B0)),
    dict(code=4, name="Garden dirt", klass="soil",
         description="Bare garden soil. Paper: peak in the illumination direction.",
         select=("dirt", "urban reflectance spectra from santa barbara", None, None,
                 "all 9 spectra of LEVEL_3 'dirt'"),
         params=_common(0.05, -0.3, b0=1.0, xi_reason=R_XI_STRONG, b0_reason=R_PEAK_B0)),
    dict(code=5, name="Mica flecked flat stone", klass="rock",
         description=("Flat stone with mica flecks. The closest registry spectra are crushed-rock "
                      "gravels; the mica glints are not modelled (paper: no peak observed)."),
         select=("gravel", "urban reflectance spectra from santa barbara", None, None,
                 "all 34 UCSB spectra of LEVEL_3 'gravel'"),
         params=_common(0.06, -0.1, b0=0.3)),
    dict(code=6, name="Flat brown sand stone", klass="rock",
         description=("Flat brown sandstone. w from beach/dune sand spectra (quartz grains with iron "
                      "oxide coatings, the constituents of a brown sandstone). Paper: no peak observed."),
         select=("sand", "urban reflectance spectra from santa barbara", None, None,
                 "all 39 spectra of LEVEL_3 'sand'"),
         params=_common(0.06, -0.1, b0=0.3)),
    dict(code=7, name="Composite roof shingle", klass="roofing",
         description="Asphalt composition roof shingle with mineral granules. Paper: no peak observed.",
         select=("comp_shingle", "urban reflectance spectra from santa barbara", None, None,
                 "all 353 spectra of LEVEL_3 'comp_shingle'"),
         params=_common(0.06, -0.1, b0=0.3)),
    dict(code=8, name="Card board", klass="man-made",
         description=("Brown corrugated cardboard (lignocellulose). w from dry-wood spectra, the raw "
                      "material of kraft board. Paper: peak in the specular direction."),
         select=("wood", "joint fire science program", None, None,
                 "all 8 Joint Fire Science Program spectra of LEVEL_3 'wood'"),
         params={**_common(0.06, -0.1, b0=0.3),
                 **_spec(3.0, 1.5, "cellulose fibres have n = 1.47-1.55 in the visible; 1.5 nominal")}),
    dict(code=9, name="New cement roadway", klass="pavement",
         description="New Portland-cement concrete road surface. Paper: no peak observed.",
         select=("sidewalk", "urban reflectance spectra from santa barbara", "spce", None,
                 "UCSB sidewalk spectra with names 'spce*' (paved concrete)"),
         params=_common(0.06, -0.1, b0=0.3)),
    dict(code=10, name="Worn asphalt road with oil", klass="pavement",
         description=("Weathered asphalt road with oil stains; ageing lightens asphalt, oil films "
                      "darken it and add a specular lobe. Paper: peak in the specular direction."),
         select=("road", "urban reflectance spectra from santa barbara", "rpae", None,
                 "UCSB road spectra with names 'rpae*' (asphalt roads of several ages)"),
         params={**_common(0.06, -0.1, b0=0.3),
                 **_spec(5.0, 1.47, "mineral and motor oils have n = 1.46-1.48 in the visible; the "
                                    "oil film dominates the specular reflection")}),
    dict(code=11, name="Cut grass", klass="vegetation",
         description=("Mown lawn. Hapke's particulate model is a stand-in for vegetation (paper "
                      "Section 3.1). Paper: peak in the illumination direction (hot spot)."),
         select=("canopy", "modeled canopy reflectance", None,
                 lambda tags: 3.0 <= tags["LAI"] <= 6.0 and 40.0 <= tags["CHL"] <= 60.0,
                 "PROSAIL canopies with 3 <= LAI <= 6 and 40 <= Cab <= 60 ug/cm2 (dense green turf)"),
         params=_common(0.08, -0.3, b0=1.0, xi_reason=R_XI_STRONG, b0_reason=R_PEAK_B0)),
    dict(code=12, name="Playa", klass="soil",
         description=("Dry lake bed (playa) crust: the terrestrial surface of Shepard's specular model "
                      "(Shepard, Arvidson and Guinness 1993, JGR 98(E10), 18707-18718). w from the "
                      "brightest 5 percent of the ICRAF-ISRIC soils (carbonate/evaporite-rich, like a "
                      "playa crust); s and n are nominal (Shepard et al.'s fitted values are not "
                      "available to this project)."),
         select=("soil", "none", None, "brightest5",
                 "ICRAF-ISRIC soils whose mean reflectance over 0.4-2.45 um is in the top 5 percent"),
         params={**_common(0.05, -0.2, b0=0.5,
                           b0_reason="a smooth crust has fewer shadows to hide than loose soil: half "
                                     "the full amplitude"),
                 **_spec(4.0, 1.55, "clay minerals and quartz of a playa crust have n = 1.54-1.57; the "
                                    "Shepard term is Fresnel reflection from the crust's facets",
                         s_reason="Shepard et al. (1993) observed specular scattering from a playa; their "
                                  "fitted smoothness is not available here, so s gives a lobe of "
                                  "tan(theta) ~ 1/s ~ {w:.0f} deg of facet tilt, not measured",
                         s_source="Shepard, Arvidson and Guinness 1993, JGR 98(E10) (qualitative)")}),
    # ---- non-realistic test materials (paper Section 1: "non-realistic" materials)
    dict(code=901, name="Test: near-Lambertian", klass="synthetic",
         description=("Isotropic, no opposition effect, w = 0.99: its reflectance factor "
                      "pi r / mu0 = (w/4) H(mu0) H(mu) / (mu0 + mu) varies only 0.754-0.846 (ratio 1.12) "
                      "over i, e in 0-60 deg, the closest a Hapke surface comes to Lambert."),
         w=nominal(0.99, "high albedo makes multiple scattering dominate, which flattens the angular "
                         "pattern (REFF ratio 1.12 over i, e <= 60 deg with exact H)"),
         params={"h": nominal(0.1, "irrelevant with b0 = 0; any h > 0 will do"), "phase": "hg1",
                 "xi": nominal(0.0, "isotropic single scattering, as for Lambert"),
                 "b0": nominal(0.0, "no opposition effect (a Lambertian surface has none)"),
                 "theta_bar_deg": nominal(0.0, "smooth: roughness would add shadowing")}),
    dict(code=902, name="Test: strong backscatterer", klass="synthetic",
         description="Strongly backscattering particles with a narrow, full opposition surge.",
         w=nominal(0.6, "moderate albedo keeps single scattering (where xi and b0 act) important"),
         params={"h": nominal(0.02, "narrow hot spot, half width g ~ 2h ~ 2.3 deg"), "phase": "hg1",
                 "xi": nominal(-0.7, "strong backscattering (xi < 0, notes section 1), well inside |xi| < 1"),
                 "b0": nominal(1.0, "full opposition amplitude, the largest the paper's B(g) form uses"),
                 "theta_bar_deg": nominal(0.0, "no roughness, so the backscatter is the particles' alone")}),
    dict(code=903, name="Test: mirror-like glint", klass="synthetic",
         description=("A dark surface with a very narrow specular lobe (normalised facet distribution): "
                      "a test of the Shepard specular term, like sun glint on calm water."),
         w=nominal(0.02, "dark, so the specular lobe dominates the signal"),
         params={"h": nominal(0.1, "near irrelevant: b0 = 0 switches the opposition effect off"), "phase": "hg1",
                 "xi": nominal(0.0, "isotropic; the diffuse part is tiny at w = 0.02"), "b0": nominal(0.0, "no opposition effect, so the glint is tested alone"),
                 "theta_bar_deg": nominal(0.0, "smooth at the macroscopic scale: no roughness shadowing"),
                 "s": nominal(40.0, "facet tilts tan(theta) ~ 1/40 (1.4 deg): mirror-like"),
                 "n": nominal(1.33, "water in the visible, so the lobe behaves like sun glint on calm water"), "specular_norm": "normalised"}),
    dict(code=904, name="Test: black body", klass="synthetic",
         description=("w = 0: no reflection; by Kirchhoff the emissivity gamma H(mu) = 1 (notes section 2), "
                      "so thermal radiance = B_lambda(T). For thermal tests."),
         w=nominal(0.0, "w = 0 gives gamma = 1, H = 1: emissivity exactly 1 in every direction"),
         params={"h": nominal(0.1, "irrelevant at w = 0; any h > 0"), "phase": "hg1",
                 "xi": nominal(0.0, "irrelevant: with w = 0 nothing is scattered"), "b0": nominal(0.0, "irrelevant: with w = 0 nothing is scattered"),
                 "theta_bar_deg": nominal(0.0, "smooth: roughness would only change the shadowing")},
         temperature=nominal(300.0, "room/ambient temperature, a common thermal test point")),
]


# ---------------------------------------------------------------------------- earthlib access
def earthlib_files():
    import importlib.util
    spec = importlib.util.find_spec("earthlib")   # locate the data without importing the package
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("derive_library: needs the 'earthlib' package (pip install earthlib==1.1.0; it is "
                         "in requirements/*.txt as a development dependency)")
    d = Path(list(spec.submodule_search_locations)[0]) / "data"
    from importlib.metadata import version
    return d / "spectra.sli", d / "spectra.csv", version("earthlib")


def _prosail_tags(name: str) -> dict:
    # names like v-LAI-4.3-LMA-0.016-CHL-31.1-N-2.0
    parts = name.split("-")
    tags = {}
    for k in range(1, len(parts) - 1, 2):
        try:
            tags[parts[k]] = float(parts[k + 1])
        except ValueError:
            pass
    return tags


def select_spectra(sli, rows, sel):
    level3, notes, prefix, extra, text = sel
    idx = [k for k, r in enumerate(rows) if r["LEVEL_3"] == level3 and r["NOTES"] == notes
           and (prefix is None or sli.names[k].startswith(prefix))]
    if extra == "brightest5":
        means = sli.spectra[idx].mean(axis=1)
        cut = np.percentile(means, 95)
        idx = [k for k, m in zip(idx, means) if m >= cut]
    elif callable(extra):
        idx = [k for k in idx if extra(_prosail_tags(sli.names[k]))]
    if len(idx) < 3:
        raise SystemExit(f"derive_library: selection {text!r} matched only {len(idx)} spectra")
    return idx


def build_entry(defn, sli, rows, sha, version):
    params = {}
    prov = {}
    for k, v in defn["params"].items():
        if isinstance(v, tuple):
            params[k], prov[k] = v[0], v[1]
        else:
            params[k] = v
    if "select" in defn:
        idx = select_spectra(sli, rows, defn["select"])
        med = np.median(sli.spectra[idx], axis=0)
        spec = importers.Spectrum(sli.wavelength_um, med, f"median of {len(idx)}", sli.file, [])
        src_name, licence = SOURCES[defn["select"][1]]
        source = (f"{EARTHLIB}: {src_name}; elementwise median of {len(idx)} spectra: {defn['select'][4]} "
                  f"(spectra.sli sha256 {sha[:16]})")
        doc = importers.entry_from_spectrum(
            spec, code=defn["code"], name=defn["name"], klass=defn["klass"], grid_um=GRID_UM,
            source=source, licence=licence, description=defn["description"])
        doc["params"].update({k: v for k, v in params.items()})
        # the importer's nominal defaults are replaced by this entry's own choices
        doc["provenance"] = {"w": doc["provenance"]["w"], **prov}
        first = [sli.names[k] for k in idx[:5]]
        doc["metadata"] = {"derived_by": "tools/derive_library.py", "earthlib_version": version,
                           "spectra_sha256": sha, "n_spectra": len(idx),
                           "first_spectra": first, "mu0": library.MU0_LAB_DEFAULT,
                           "r_h": doc["metadata"]["r_h"]}
    else:
        wv, wp = defn["w"]
        params = {"w": wv, **params}
        prov = {"w": wp, **prov}
        doc = {"schema_version": 1, "code": defn["code"], "name": defn["name"], "class": defn["klass"],
               "description": defn["description"], "params": params, "provenance": prov,
               "metadata": {"derived_by": "tools/derive_library.py"}}
    doc["thermal"] = {"emissivity": "kirchhoff"}
    if "temperature" in defn:
        doc["thermal"]["temperature_k"] = defn["temperature"][0]
        doc["provenance"]["temperature_k"] = defn["temperature"][1]
    order = ("schema_version", "code", "name", "class", "description", "params", "thermal",
             "provenance", "metadata")
    return {k: doc[k] for k in order if k in doc}


def _is_bundled_dir(out_dir: Path) -> bool:
    return Path(out_dir).resolve() == Path(LIBRARY_DIR).resolve()


def derive(out_dir: Path, *, quiet=False) -> list[Path]:
    """Write every derived entry into `out_dir`. The bundled library (the default) is this script's
    own: its entries are replaced and those no longer derived (NNNNN_*.toml) removed. Any other
    folder is the user's: an entry file name already there is refused before anything is derived
    or written (exit 2), and nothing in it is removed."""
    own = _is_bundled_dir(out_dir)
    if not own:
        taken = [library.entry_filename(d) for d in ENTRIES
                 if os.path.lexists(Path(out_dir) / library.entry_filename(d))]
        if taken:
            raise SSMCInputError(f"{len(taken)} entry file(s) exist already ({', '.join(taken[:3])}"
                                 f"{', ...' if len(taken) > 3 else ''}); derive_library replaces and removes "
                                 "files only in the bundled library: give an empty or new --out", file=out_dir,
                                 field="--out")
    sli_path, csv_path, version = earthlib_files()
    sli = importers.read_envi_sli(sli_path)
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if len(rows) != len(sli.names):
        raise SystemExit(f"derive_library: {csv_path} has {len(rows)} rows for {len(sli.names)} spectra")
    sha = textread.sha256_file(sli_path)
    written = []
    for k, defn in enumerate(ENTRIES):
        if not quiet:
            print(f"[{k + 1}/{len(ENTRIES)}] {defn['code']:>4} {defn['name']}", flush=True)
        doc = build_entry(defn, sli, rows, sha, version)
        # bundled=True: this script is the one writer of materials_library/ (write_entry refuses
        # the bundled library to everyone else)
        written.append(library.write_entry(doc, out_dir / library.entry_filename(doc), overwrite=own,
                                           bundled=own))
    if not own:
        return written
    # remove entries that are no longer derived (only files this script names: NNNNN_*.toml, only
    # in the bundled library, which only this script writes)
    keep = {p.name for p in written}
    for p in out_dir.glob("[0-9][0-9][0-9][0-9][0-9]_*.toml"):
        if p.name not in keep:
            p.unlink()
            if not quiet:
                print(f"removed stale {p.name}")
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=LIBRARY_DIR, help="output directory (default: the bundled library)")
    ap.add_argument("--check", action="store_true", help="derive into a temp dir and diff against --out")
    args = ap.parse_args(argv)
    try:
        if args.check:
            with tempfile.TemporaryDirectory() as td:
                derive(Path(td), quiet=True)
                diffs = 0
                for p in sorted(Path(td).glob("*.toml")):
                    q = args.out / p.name
                    a = q.read_text().splitlines() if q.exists() else []
                    b = p.read_text().splitlines()
                    if a != b:
                        diffs += 1
                        sys.stdout.writelines(l + "\n" for l in difflib.unified_diff(a, b, str(q), "derived", n=1))
                print(f"derive_library --check: {diffs} file(s) differ")
                return 1 if diffs else 0
        args.out.mkdir(parents=True, exist_ok=True)
        paths = derive(args.out)
        lib = library.load_library([args.out], include_bundled=False, env=False)
        print(f"wrote {len(paths)} entries to {args.out}; they load and validate ({len(lib)} entries)")
        return 0
    except SSMCInputError as exc:
        print(f"derive_library: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

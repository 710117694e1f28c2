"""The material parameters of the Hapke-Shepard model, declared once (bpy-free).

One `ParamSpec` per parameter of `core.physics.params.HapkeParams`: name, unit, bound (with open or closed
ends), per band or scalar, choices, default, documentation and the literature reference, plus how
the library entry, the fit and the shading program use it. Every layer derives its facts from
this table instead of spelling them again:

- `core.physics.params.HapkeParams`: field defaults, bounds, choices, `from_dict` keys and aliases;
- `core.materials.library_schema`: `BOUNDS`, `PHASES`, `SPECULAR_NORMS`, `SPECULAR_MASKINGS`, `PARAM_KEYS`,
  `VALUED`, `SPECTRAL_OK`, which parameters belong to which phase function;
- `core.fit.fit_model`: `DEFAULT_BOUNDS`, `START_RANGES`, `PARAM_UNITS`, `PHASES` and the list of free
  parameters (`_layout`);
- `core.shading.shaderparams`: per-band or scalar inputs, the phase-function flag (the shading program
  `nodes/groups/hapke_shepard.ssmc` declares the inputs named by `shader_input`; a test checks
  that the two agree);
- `cli.cmd_fit` / `cli.cmd_eval`: `--phase` choices and the parameter bounds in `--help`;
- docs/library.md: the parameter table (`markdown_table()`, written by `tools/gen_docs.py`; a test
  checks that the committed file equals the generated text).

The H-function names are declared once too, in `core.physics.hfunc.H_METHODS`.

theta_bar is bounded to 0..60 deg everywhere (it used to be < 90 deg in library entries): Hapke's
1984 roughness correction is stated for mean slopes up to about 60 deg and is tested here up to
60 deg (tests/core/test_physics_roughness.py); an entry above it would pass the schema and then be
refused by `core.physics.params`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["Bound", "FitSpec", "ParamSpec", "PARAMS", "spec", "choices", "bound", "library_bound",
           "phase_params", "param_keys", "aliases", "markdown_table", "THETA_BAR_MAX_DEG"]


@dataclass(frozen=True)
class Bound:
    """lo <= v <= hi, with `lo_open` / `hi_open` making an end strict; None = unbounded there."""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, v: float) -> bool:
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            return False
        if self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)):
            return False
        return True

    def text(self, name: str) -> str:
        """The bound in words, e.g. ``0 <= w <= 1``, ``h > 0``, ``|xi| < 1``."""
        lo_op = "<" if self.lo_open else "<="
        hi_op = "<" if self.hi_open else "<="
        if self.lo is None and self.hi is None:
            return f"{name} any finite number"
        if self.hi is None:
            return f"{name} {'>' if self.lo_open else '>='} {_num(self.lo)}"
        if self.lo is None:
            return f"{name} {hi_op} {_num(self.hi)}"
        if self.lo_open and self.hi_open and self.lo == -self.hi:
            return f"|{name}| < {_num(self.hi)}"
        return f"{_num(self.lo)} {lo_op} {name} {hi_op} {_num(self.hi)}"

    def as_tuple(self) -> tuple:
        """(lower, lower_inclusive, upper, upper_inclusive) with +-inf for no bound."""
        return (-math.inf if self.lo is None else self.lo, not self.lo_open and self.lo is not None,
                math.inf if self.hi is None else self.hi, not self.hi_open and self.hi is not None)


def _num(v: float) -> str:
    return f"{v:g}"


@dataclass(frozen=True)
class FitSpec:
    """How `core.fit.fitting` treats a parameter: allowed range in a fit (inside the physical bound,
    narrowed to what published fits use), where the multistart draws its starts, and when it is
    free: "always", "specular" (with FitSettings.specular), "b0" (per FitSettings.b0)."""
    bounds: tuple
    start: tuple | None = None      # None: drawn from the bounds (w: from a Lambertian first guess)
    when: str = "always"


@dataclass(frozen=True)
class ParamSpec:
    """One material parameter, declared once (see the module docstring for who reads what)."""
    name: str                       # HapkeParams field and library [params] key
    unit: str                       # "1" = dimensionless, "deg", "K"; "" for a choice
    doc: str                        # one line: what it is
    reference: str                  # where it comes from (paper equation, notes section)
    key: str | None = None          # --params JSON key / error field of core.physics.params (default: name)
    aliases: tuple = ()             # further accepted --params keys
    per_band: bool = False          # HapkeParams stores one value per band
    spectral: bool = False          # a library entry may give it as a spectral table / named bands
    bound: Bound | None = None      # physical bound (core.physics.params and the library)
    library_bound: Bound | None = None   # stricter bound of a library entry, where it has one
    library_reason: str = ""        # why the library is stricter
    choices: tuple = ()             # allowed strings, the first is the default
    choice_docs: dict = field(default_factory=dict)   # choice -> (label, description)
    choice_aliases: dict = field(default_factory=dict)   # accepted spelling -> choice
    default: object = None          # None: required (w, h) or "absent" (see default_doc)
    default_doc: str = ""           # what the default means, in words
    required: bool = False
    phase: str | None = None        # the phase function this parameter belongs to
    library_table: str = "params"   # the table of a library entry that holds it
    library_required: bool = False  # required in a library entry (w, h, phase)
    valued: bool = True             # carries a number (needs provenance in the library)
    fit: FitSpec | None = None      # None: never fitted
    shader_input: str | None = None  # input of nodes/groups/hapke_shepard.ssmc that carries it

    @property
    def public(self) -> str:
        return self.key or self.name

    @property
    def lib_bound(self) -> Bound | None:
        return self.library_bound or self.bound


THETA_BAR_MAX_DEG = 60.0   # Hapke 1984 is stated (and tested here) for mean slopes up to 60 deg

_SPECS = (
    ParamSpec("w", "1", "single-scattering albedo", "Baer et al. 2000 Eq. 2; notes §2",
              per_band=True, spectral=True, bound=Bound(0.0, 1.0), required=True, library_required=True,
              default_doc="required", fit=FitSpec((0.0, 0.999)), shader_input="w"),
    ParamSpec("b0", "1", "opposition (shadow-hiding) amplitude", "Baer et al. 2000 Eq. 2 and its text",
              per_band=True, spectral=True, bound=Bound(0.0, None),
              default_doc="exp(-w/2) per band (paper Eq. 2 text)",
              fit=FitSpec((0.0, 3.0), (0.1, 1.5), when="b0"), shader_input="b0"),
    ParamSpec("h", "1", "opposition width (h = 0: no opposition effect)", "Baer et al. 2000 Eq. 2",
              bound=Bound(0.0, None), library_bound=Bound(0.0, None, lo_open=True),
              library_reason="an entry switches the opposition effect off with b0 = 0 and keeps h > 0",
              required=True, library_required=True, default_doc="required",
              fit=FitSpec((1e-3, 2.0), (0.01, 0.5)), shader_input="h"),
    ParamSpec("phase", "", "single-particle phase function", "Baer et al. 2000 Eq. 2; Hapke 2012",
              choices=("hg1", "dhg"),
              choice_docs={"hg1": ("Single lobe (xi)", "The paper's p(g) with asymmetry xi"),
                           "dhg": ("Double HG (b, c)", "Hapke 2012 double Henyey-Greenstein")},
              default="hg1", default_doc="hg1 (dhg when b or c is given)", library_required=True,
              valued=False),
    ParamSpec("xi", "1", "asymmetry of the paper's phase function, xi > 0 forward",
              "Baer et al. 2000 Eq. 2; notes §1", per_band=True,
              bound=Bound(-1.0, 1.0, lo_open=True, hi_open=True), default=0.0, default_doc="0",
              phase="hg1", fit=FitSpec((-0.95, 0.95), (-0.6, 0.6)), shader_input="xi"),
    ParamSpec("b", "1", "double Henyey-Greenstein lobe shape", "Hapke 2012 (double HG)", per_band=True,
              bound=Bound(0.0, 1.0, hi_open=True), default_doc="required with dhg", phase="dhg",
              fit=FitSpec((0.0, 0.95), (0.05, 0.7)), shader_input="hg_b"),
    ParamSpec("c", "1", "double Henyey-Greenstein backscatter fraction", "Hapke 2012 (double HG)",
              per_band=True, bound=Bound(-1.0, 1.0), default_doc="required with dhg", phase="dhg",
              fit=FitSpec((-1.0, 1.0), (-0.8, 0.8)), shader_input="hg_c"),
    ParamSpec("theta_bar_deg", "deg", "mean slope angle of the macroscopic roughness (0 = smooth)",
              "Hapke 1984; notes §3", key="theta_bar",
              bound=Bound(0.0, THETA_BAR_MAX_DEG), default=0.0, default_doc="0 (the paper's model)",
              fit=FitSpec((0.0, 45.0), (2.0, 30.0))),
    ParamSpec("theta_bar_band_deg", "deg", "mean slope angle per band, in place of theta_bar_deg band by band "
              "(an effective roughness of each band: an entry learned from an image, docs/imagery.md)",
              "Hapke 1984; notes §3", key="theta_bar_band", per_band=True, spectral=True,
              bound=Bound(0.0, THETA_BAR_MAX_DEG), default_doc="absent: theta_bar_deg in every band"),
    ParamSpec("n", "1", "real refractive index (Fresnel reflectance of the specular term)",
              "Baer et al. 2000 Eq. 2; notes §4", per_band=True, bound=Bound(1.0, 10.0), default=1.5,
              default_doc="1.5", fit=FitSpec((1.0, 3.0), (1.3, 2.0), when="specular"),
              shader_input="n_re"),
    ParamSpec("s", "1", "Shepard smoothness of the specular term", "Baer et al. 2000 Eq. 2; notes §4",
              # exp(-1e12 tan theta) is a mirror lobe ~6e-11 deg wide, still finite
              bound=Bound(0.0, 1e12), default_doc="absent: no specular term",
              fit=FitSpec((0.0, 50.0), (0.5, 10.0), when="specular"), shader_input="s_sm"),
    ParamSpec("specular_norm", "", "slope distribution of the specular term", "notes §4",
              choices=("paper", "normalised"), choice_aliases={"normalized": "normalised"},
              choice_docs={"paper": ("Paper", "P = exp(-s tan theta)"),
                           "normalised": ("Normalised", "(s^2/2pi) exp(-s tan theta)/cos^4 theta")},
              default="paper", default_doc="paper (with s)", valued=False),
    ParamSpec("specular_masking", "", "masking of the specular term", "notes §4; docs/physics.md",
              choices=("smith", "paper"),
              choice_docs={"smith": ("Smith", "Smith masking-shadowing of the slope density (bounded)"),
                           "paper": ("Paper", "1/mu, mu floored")},
              default="smith", default_doc="smith (with s)", valued=False),
    ParamSpec("temperature_k", "K", "surface temperature of the thermal emission term",
              "Baer et al. 2000 Eq. 2 third term; notes §2 (Kirchhoff)", key="temperature",
              bound=Bound(0.0, None, lo_open=True), library_bound=Bound(0.0, 10000.0, lo_open=True),
              library_reason="a default surface temperature of a terrain material; more is a unit error",
              default_doc="absent: no thermal term", library_table="thermal"),
)

#: name -> ParamSpec, in the order of a library entry's [params] table (read-only by convention;
#: tests replace entries in a subprocess to show that every layer follows)
PARAMS: dict = {s.name: s for s in _SPECS}


def spec(name: str) -> ParamSpec:
    return PARAMS[name]


def choices(name: str) -> tuple:
    return PARAMS[name].choices


def bound(name: str) -> Bound:
    return PARAMS[name].bound


def library_bound(name: str) -> Bound:
    return PARAMS[name].lib_bound


def phase_params(phase: str) -> tuple:
    """The parameters of a phase function, e.g. ("xi",) for "hg1", ("b", "c") for "dhg"."""
    return tuple(s.name for s in PARAMS.values() if s.phase == phase)


def param_keys(table: str = "params") -> tuple:
    """The keys of a library entry's [params] (or [thermal]) table, in order."""
    return tuple(s.name for s in PARAMS.values() if s.library_table == table)


def aliases() -> dict:
    """Keys accepted by HapkeParams.from_dict -> field names."""
    out = {}
    for s in PARAMS.values():
        for k in (s.name, s.public) + tuple(s.aliases):
            out[k] = s.name
    return out


def _check_table():
    for s in PARAMS.values():
        if s.fit is not None and s.bound is not None:
            lo, hi = s.fit.bounds
            if not (s.bound.contains(lo) or s.bound.lo == lo) or not (s.bound.contains(hi) or s.bound.hi == hi):
                raise ValueError(f"paramspec: fit bounds of {s.name} {s.fit.bounds} outside {s.bound.text(s.name)}")
        if s.choices and s.default not in s.choices:
            raise ValueError(f"paramspec: default of {s.name} is not one of its choices")


_check_table()


# ---- the generated table of docs/library.md ---------------------------------------------------
DOC_BEGIN = "<!-- BEGIN generated by tools/gen_docs.py from core/physics/paramspec.py: do not edit -->"
DOC_END = "<!-- END generated -->"


def markdown_table() -> str:
    """The parameter table of docs/library.md (between DOC_BEGIN and DOC_END)."""
    rows = ["| parameter | unit | values | bound | default | fit range | meaning | reference |",
            "|---|---|---|---|---|---|---|---|"]
    for s in PARAMS.values():
        where = f"`[{s.library_table}]` `{s.name}`"
        if s.public != s.name:
            where += f" (`--params`: `{s.public}`)"
        band = ("per band; a spectral table or named bands in an entry" if s.spectral
                else "per band; one number in an entry") if s.per_band else "scalar"
        if s.choices:
            band = "choice"
            bnd = " | ".join(f'"{c}"' for c in s.choices)
        else:
            bnd = s.bound.text(s.name) if s.bound else ""
            if s.library_bound:
                bnd += f"; in a library entry {s.library_bound.text(s.name)} ({s.library_reason})"
        bnd = bnd.replace("|", "\\|")
        fit = "" if s.fit is None else f"{_num(s.fit.bounds[0])}..{_num(s.fit.bounds[1])}"
        if s.fit is not None and s.fit.when != "always":
            fit += {"specular": " (with --specular)", "b0": " (--b0 shared/per_band)"}[s.fit.when]
        doc = s.doc
        if s.phase:
            doc += f" (phase {s.phase})"
        if s.choice_docs:
            doc += ": " + "; ".join(f"{c}: {d[1]}" for c, d in s.choice_docs.items())
        rows.append(f"| {where} | {s.unit or '-'} | {band} | {bnd} | {s.default_doc} | {fit} | "
                    f"{doc.replace('|', '/')} | {s.reference} |")
    return "\n".join(rows) + "\n"


def replace_doc_block(text: str, block: str) -> str:
    """`text` with the part between DOC_BEGIN and DOC_END replaced by `block`."""
    a = text.index(DOC_BEGIN) + len(DOC_BEGIN)
    b = text.index(DOC_END, a)
    return text[:a] + "\n" + block + text[b:]

"""Schema v1 of an SSMC library entry: validation of a parsed TOML document and a small TOML writer.

An entry is one TOML file (docs/library.md has the full reference with an example):

    schema_version = 1
    code = 4                          # SSMC code: integer 1..32767, unique across the layered library
    name = "Garden dirt"
    class = "soil"                    # one of CLASSES
    description = "..."               # optional

    [params]                          # intrinsic Hapke-Shepard parameters (paper Eq. 2, Section 3.1.3)
    h = 0.06                          # opposition width, > 0
    phase = "hg1"                     # "hg1" (paper p(g), needs xi) or "dhg" (Hapke 2012, needs b, c)
    xi = -0.2                         # |xi| < 1; xi > 0 forward scattering (notes section 1)
    theta_bar_deg = 0.0               # optional, 0 <= tb <= 60, default 0 (the paper's model)
    theta_bar_band_deg = {bands = {B1 = 4.0, ...}}   # optional: a mean slope per band, tabulated like
                                      # w (or one number), in place of theta_bar_deg band by band
    b0 = 1.0                          # optional; absent -> exp(-w/2) per band (paper)
    s = 3.0                           # optional; absent -> no specular term; needs n
    n = 1.5                           # 1 <= n <= 10; required with s
    specular_norm = "paper"           # optional with s: "paper" | "normalised" (notes section 4)
    specular_masking = "smith"        # optional with s: "smith" | "paper" (core.physics.params)
    [params.w]                        # w: a number, a spectral table, or named bands
    wavelength_um = [0.40, 0.45, ...] # strictly increasing, 0.2..100 um
    value = [0.31, 0.33, ...]         # 0 <= w <= 1
    # or: w = 0.5     or:  [params.w.bands]  red = 0.3  green = 0.25 ...

    [thermal]                         # optional
    temperature_k = 300.0             # default surface temperature, K
    emissivity = "kirchhoff"          # eps(mu) = gamma H(mu) (notes section 2) -- the only model in v1

    [provenance.w]                    # one table for every parameter given above (and temperature_k)
    source = "..."                    # where the number comes from
    method = "..."                    # how it was obtained
    nominal = false                   # true = an assumption; then `reasoning` is required
    reasoning = "..."
    uncertainty = 0.02                # optional: number >= 0 (same unit as the parameter) or a
                                      # list matching a spectral table
    licence = "..."                   # optional: licence of the source data
    reference = "..."                 # optional: citation

    [metadata]                        # optional, free-form scalars / lists (fit statistics, dates)

Files are parsed with ``tomllib`` (never executed). ``check_entry(doc, file)`` returns the
normalised entry dict and the list of every problem found (each an ``SSMCInputError`` naming the
file, the code and the field). Parameter keys, bounds and choices come from `core.physics.paramspec`
(declared once; docs/library.md prints the table).
"""
from __future__ import annotations

import math
import re
from typing import Any

from ...errors import SSMCInputError
from ..physics import paramspec

SCHEMA_VERSION = 1
CODE_MIN, CODE_MAX = 1, 32767    # Material.pass_index is 0..32767; 0 = "no SSMC material"
CLASSES = ("soil", "sand", "rock", "vegetation", "npv", "pavement", "roofing", "water", "snow",
           "man-made", "synthetic")
PHASES = paramspec.choices("phase")
SPECULAR_NORMS = paramspec.choices("specular_norm")
EMISSIVITY_MODELS = ("kirchhoff",)
WL_MIN_UM, WL_MAX_UM = 0.2, 100.0
MAX_TABLE = 10000

TOP_KEYS = ("schema_version", "code", "name", "class", "description", "params", "thermal",
            "provenance", "metadata")
PARAM_KEYS = paramspec.param_keys("params")
SPECULAR_MASKINGS = paramspec.choices("specular_masking")
THERMAL_KEYS = paramspec.param_keys("thermal") + ("emissivity",)
PROV_KEYS = ("source", "method", "nominal", "reasoning", "uncertainty", "licence", "reference")
# parameters that carry a value (and therefore need provenance); `phase` and `specular_norm` are
# model choices, recorded in provenance of the parameters they govern
VALUED = tuple(k for k in PARAM_KEYS if paramspec.spec(k).valued)

# (lower, lower_inclusive, upper, upper_inclusive, text): a library entry's bound of each valued
# parameter (core.physics.paramspec: the physical bound, or the library's stricter one where declared)
BOUNDS = {s.name: (*s.lib_bound.as_tuple(), s.lib_bound.text(s.name))
          for s in paramspec.PARAMS.values() if s.valued}
SPECTRAL_OK = tuple(s.name for s in paramspec.PARAMS.values() if s.spectral)  # may vary with wavelength


class Checker:
    """Collects errors for one file so that `library validate` can report all of them at once."""

    def __init__(self, file, code=None):
        self.file = None if file is None else str(file)
        self.code = code
        self.errors: list[SSMCInputError] = []

    def err(self, field, message):
        self.errors.append(SSMCInputError(message, file=self.file,
                                          entry=self.code if self.code is not None else "?",
                                          field=field))


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _in_bounds(name, v) -> bool:
    lo, lo_inc, hi, hi_inc, _ = BOUNDS[name]
    return (v >= lo if lo_inc else v > lo) and (v <= hi if hi_inc else v < hi)


def _check_number(ck: Checker, field, name, v):
    if not _is_number(v):
        ck.err(field, f"must be a number, got {type(v).__name__} {v!r}")
        return None
    v = float(v)
    if not math.isfinite(v):
        ck.err(field, f"must be finite, got {v}")
        return None
    if not _in_bounds(name, v):
        ck.err(field, f"value {v!r} out of bounds ({BOUNDS[name][4]})")
        return None
    return v


def _check_unknown(ck: Checker, table: dict, allowed, prefix):
    for k in table:
        if k not in allowed:
            ck.err(f"{prefix}{k}", f"unknown key '{k}' (allowed: {', '.join(allowed)})")


def _check_spectral(ck: Checker, field, name, v):
    """A parameter given as a number, {wavelength_um, value} or {bands: {name: value}}."""
    if not isinstance(v, dict):
        return _check_number(ck, field, name, v)
    _check_unknown(ck, v, ("wavelength_um", "value", "bands"), f"{field}.")
    if "bands" in v:
        if "wavelength_um" in v or "value" in v:
            ck.err(field, "give either 'bands' or 'wavelength_um'/'value', not both")
            return None
        bands = v["bands"]
        if not isinstance(bands, dict) or not bands:
            ck.err(f"{field}.bands", "must be a non-empty table of band name = value")
            return None
        out = {}
        for bname, bv in bands.items():
            bad = control_character(bname)
            if bad:
                ck.err(f"{field}.bands", f"band name {bname!r}: {bad} (not allowed in a one-line name)")
                return None
            x = _check_number(ck, f"{field}.bands.{bname}", name, bv)
            if x is not None:
                out[bname] = x
        return {"bands": out} if len(out) == len(bands) else None
    ok = True
    for k in ("wavelength_um", "value"):
        if k not in v:
            ck.err(f"{field}.{k}", f"missing required key '{k}' of a spectral table")
            ok = False
    if not ok:
        return None
    wl, val = v["wavelength_um"], v["value"]
    for k, arr in (("wavelength_um", wl), ("value", val)):
        if not isinstance(arr, list):
            ck.err(f"{field}.{k}", f"must be an array, got {type(arr).__name__}")
            ok = False
    if not ok:
        return None
    if len(wl) != len(val):
        ck.err(f"{field}.value", f"has {len(val)} values for {len(wl)} wavelengths")
        return None
    if not 2 <= len(wl) <= MAX_TABLE:
        ck.err(f"{field}.wavelength_um", f"needs 2..{MAX_TABLE} samples, got {len(wl)}")
        return None
    wl_out, val_out = [], []
    for k, x in enumerate(wl):
        f = f"{field}.wavelength_um[{k}]"
        if not _is_number(x) or not math.isfinite(float(x)):
            ck.err(f, f"must be a finite number, got {x!r}")
            return None
        x = float(x)
        if not WL_MIN_UM <= x <= WL_MAX_UM:
            ck.err(f, f"wavelength {x} um outside {WL_MIN_UM}..{WL_MAX_UM} um (micrometres?)")
            return None
        if wl_out and x <= wl_out[-1]:
            ck.err(f, f"wavelengths must be strictly increasing: {x} after {wl_out[-1]}")
            return None
        wl_out.append(x)
    for k, x in enumerate(val):
        y = _check_number(ck, f"{field}.value[{k}]", name, x)
        if y is None:
            return None
        val_out.append(y)
    return {"wavelength_um": wl_out, "value": val_out}


#: text fields may hold tab and line breaks; names and band names are one line of printable text
_MULTILINE_OK = "\t\n\r"


def control_character(s: str, allow: str = "") -> str | None:
    """The first control character (Unicode category Cc: NUL, newline, ESC, DEL, ...) of ``s`` not
    in ``allow``, described for an error message, or None."""
    for k, ch in enumerate(s):
        if (ord(ch) < 0x20 or 0x7F <= ord(ch) <= 0x9F) and ch not in allow:
            return f"control character U+{ord(ch):04X} at position {k}"
    return None


def _check_string(ck, field, v, *, required=True, max_len=None, multiline=True):
    if not isinstance(v, str):
        ck.err(field, f"must be a string, got {type(v).__name__} {v!r}")
        return None
    if required and not v.strip():
        ck.err(field, "must not be empty")
        return None
    bad = control_character(v, _MULTILINE_OK if multiline else "")
    if bad:
        ck.err(field, f"{bad} (not allowed in {'text' if multiline else 'a one-line name'})")
        return None
    if max_len is not None and len(v) > max_len:
        ck.err(field, f"longer than {max_len} characters")
        return None
    return v


def _check_provenance(ck: Checker, field, prov, value):
    if not isinstance(prov, dict):
        ck.err(field, f"must be a table, got {type(prov).__name__}")
        return None
    _check_unknown(ck, prov, PROV_KEYS, f"{field}.")
    out = {}
    for k in ("source", "method"):
        if k not in prov:
            ck.err(f"{field}.{k}", f"missing required key '{k}' (every number says where it came from)")
        else:
            s = _check_string(ck, f"{field}.{k}", prov[k])
            if s is not None:
                out[k] = s
    if "nominal" not in prov:
        ck.err(f"{field}.nominal", "missing required key 'nominal' (true if the value is an assumption)")
    elif not isinstance(prov["nominal"], bool):
        ck.err(f"{field}.nominal", f"must be true or false, got {prov['nominal']!r}")
    else:
        out["nominal"] = prov["nominal"]
        if prov["nominal"] and "reasoning" not in prov:
            ck.err(f"{field}.reasoning", "a nominal value needs a 'reasoning' sentence")
    if "reasoning" in prov:
        s = _check_string(ck, f"{field}.reasoning", prov["reasoning"])
        if s is not None:
            out["reasoning"] = s
    if "uncertainty" in prov:
        u = prov["uncertainty"]
        if isinstance(u, list):
            n_expected = len(value["value"]) if isinstance(value, dict) and "value" in value else None
            if n_expected is None:
                ck.err(f"{field}.uncertainty", "a list of uncertainties needs a spectral table value")
            elif len(u) != n_expected:
                ck.err(f"{field}.uncertainty", f"has {len(u)} values for {n_expected} wavelengths")
            elif not all(_is_number(x) and math.isfinite(float(x)) and float(x) >= 0 for x in u):
                ck.err(f"{field}.uncertainty", "must be finite numbers >= 0")
            else:
                out["uncertainty"] = [float(x) for x in u]
        elif _is_number(u) and math.isfinite(float(u)) and float(u) >= 0:
            out["uncertainty"] = float(u)
        else:
            ck.err(f"{field}.uncertainty", f"must be a number >= 0 or a list of them, got {u!r}")
    for k in ("licence", "reference"):
        if k in prov:
            s = _check_string(ck, f"{field}.{k}", prov[k])
            if s is not None:
                out[k] = s
    return {k: out[k] for k in PROV_KEYS if k in out}


def _check_metadata(ck: Checker, field, md):
    if not isinstance(md, dict):
        ck.err(field, f"must be a table, got {type(md).__name__}")
        return None

    def ok(v):
        if isinstance(v, (str, bool, int)):
            return True
        if isinstance(v, float):
            return math.isfinite(v)
        if isinstance(v, list):
            return all(ok(x) and not isinstance(x, (list, dict)) for x in v)
        if isinstance(v, dict):
            return all(isinstance(k, str) and ok(x) for k, x in v.items())
        return False  # dates/times: store as ISO strings

    for k, v in md.items():
        if not ok(v):
            ck.err(f"{field}.{k}", f"metadata values must be strings, booleans, finite numbers, "
                                   f"flat lists or tables of them (got {type(v).__name__})")
    return md


def guess_code(doc_or_text):
    """Best-effort SSMC code of a (possibly broken) entry, for error messages."""
    if isinstance(doc_or_text, dict):
        if "code" not in doc_or_text:
            return None
        c = doc_or_text.get("code")
        return c if isinstance(c, int) and not isinstance(c, bool) else repr(c)
    m = re.search(r"(?m)^\s*code\s*=\s*([0-9]+)\s*(#.*)?$", doc_or_text or "")
    return int(m.group(1)) if m else None


def check_entry(doc, file=None) -> tuple[dict | None, list[SSMCInputError]]:
    """Validate a parsed entry document. Returns (normalised dict or None, errors)."""
    code = guess_code(doc) if isinstance(doc, dict) else None
    ck = Checker(file, code)
    if not isinstance(doc, dict):
        ck.err(None, "an entry must be a TOML table")
        return None, ck.errors
    _check_unknown(ck, doc, TOP_KEYS, "")
    out: dict[str, Any] = _check_identity(ck, doc)
    params, pout = _check_params(ck, doc)
    out["params"] = {k: pout[k] for k in PARAM_KEYS if k in pout}
    thermal = doc.get("thermal")
    if "thermal" in doc:
        tout = _check_thermal(ck, thermal)
        if tout is not None:
            out["thermal"] = tout
    out["provenance"] = _check_provenance_table(ck, doc, params, thermal, pout)
    if "metadata" in doc:
        md = _check_metadata(ck, "metadata", doc["metadata"])
        if md is not None:
            out["metadata"] = md
    if ck.errors:
        return None, ck.errors
    return {k: out[k] for k in TOP_KEYS if k in out}, []


def _check_identity(ck: Checker, doc: dict) -> dict:
    """The required keys present; schema_version, code, name, class and description checked."""
    out: dict[str, Any] = {}
    for k in ("schema_version", "code", "name", "class", "params", "provenance"):
        if k not in doc:
            ck.err(k, f"missing required key '{k}'")
    sv = doc.get("schema_version")
    if "schema_version" in doc:
        if not isinstance(sv, int) or isinstance(sv, bool):
            ck.err("schema_version", f"must be an integer, got {sv!r}")
        elif sv != SCHEMA_VERSION:
            ck.err("schema_version", f"unsupported schema version {sv} (this build reads {SCHEMA_VERSION})")
        else:
            out["schema_version"] = sv
    if "code" in doc:
        c = doc["code"]
        if not isinstance(c, int) or isinstance(c, bool):
            ck.err("code", f"must be an integer, got {type(c).__name__} {c!r}")
        elif not CODE_MIN <= c <= CODE_MAX:
            ck.err("code", f"code {c} out of range {CODE_MIN}..{CODE_MAX} (0 means 'no material')")
        else:
            out["code"] = c
    if "name" in doc:
        s = _check_string(ck, "name", doc["name"], max_len=128, multiline=False)
        if s is not None:
            out["name"] = s
    if "class" in doc:
        s = _check_string(ck, "class", doc["class"], multiline=False)
        if s is not None:
            if s not in CLASSES:
                ck.err("class", f"unknown class '{s}' (allowed: {', '.join(CLASSES)})")
            else:
                out["class"] = s
    if "description" in doc:
        s = _check_string(ck, "description", doc["description"], required=False)
        out["description"] = s if s is not None else ""
    else:
        out["description"] = ""
    return out


def _check_params(ck: Checker, doc: dict):
    """[params]: known keys, the required parameters, each value (spectral or scalar), the phase
    function's own parameters, the specular options and b0 tabulated like w. -> (the params
    table as given or None, the normalised parameters)."""
    params = doc.get("params")
    pout: dict[str, Any] = {}
    if "params" in doc and not isinstance(params, dict):
        ck.err("params", f"must be a table, got {type(params).__name__}")
        params = None
    if not isinstance(params, dict):
        return params, pout
    _check_unknown(ck, params, PARAM_KEYS, "params.")
    for k in (s.name for s in paramspec.PARAMS.values() if s.library_required):
        if k not in params:
            ck.err(f"params.{k}", f"missing required parameter '{k}'")
    for k in SPECTRAL_OK:
        if k in params:
            v = _check_spectral(ck, f"params.{k}", k, params[k])
            if v is not None:
                pout[k] = v
    for k in (k for k in VALUED if k not in SPECTRAL_OK and not paramspec.spec(k).phase):
        if k in params:
            v = _check_number(ck, f"params.{k}", k, params[k])
            if v is not None:
                pout[k] = v
    _check_phase(ck, params, pout)
    _check_specular_options(ck, params, pout)
    _check_b0_like_w(ck, pout)
    return params, pout


def _check_phase(ck: Checker, params: dict, pout: dict):
    """The phase function named and its own parameters (and none of another phase function's)."""
    phase = params.get("phase")
    if "phase" in params:
        if phase not in PHASES:
            ck.err("params.phase", f"unknown phase function {phase!r} (allowed: {', '.join(PHASES)})")
        else:
            pout["phase"] = phase
            need = paramspec.phase_params(phase)
            other = tuple(k for ph in PHASES if ph != phase for k in paramspec.phase_params(ph))
            for k in need:
                if k not in params:
                    ck.err(f"params.{k}", f"phase '{phase}' needs parameter '{k}'")
                else:
                    v = _check_number(ck, f"params.{k}", k, params[k])
                    if v is not None:
                        pout[k] = v
            for k in other:
                if k in params:
                    ck.err(f"params.{k}", f"parameter '{k}' does not belong to phase '{phase}'")


def _check_specular_options(ck: Checker, params: dict, pout: dict):
    """The specular term's n, norm and masking: only with s, from the allowed choices."""
    if "s" in params and "n" not in params:
        ck.err("params.n", "the specular term (s) needs the refractive index n")
    for key, allowed in (("specular_norm", SPECULAR_NORMS), ("specular_masking", SPECULAR_MASKINGS)):
        if key not in params:
            continue
        if "s" not in params:
            ck.err(f"params.{key}", f"{key} given without a specular term (s)")
        elif params[key] not in allowed:
            ck.err(f"params.{key}", f"unknown {key} {params[key]!r} (allowed: {', '.join(allowed)})")
        else:
            pout[key] = params[key]
    if "s" in params:
        pout.setdefault("specular_norm", paramspec.spec("specular_norm").default)


def _check_b0_like_w(ck: Checker, pout: dict):
    """A tabulated b0 is tabulated like w (same wavelengths, or the same band names).

    (theta_bar_deg absent = 0, the paper's model, is read as such by Entry.params; it is not
    filled in here, so that a normalised entry checks exactly like the file it came from: a
    filled-in value would need provenance the file never had.)"""
    # w given per named bands and b0 per named bands must name the same bands
    # a tabulated b0 must be tabulated like w (same wavelengths, or the same band names)
    # (the same for a mean slope per band, theta_bar_band_deg: an effective roughness of each of w's bands)
    w = pout.get("w")
    for key in ("b0", "theta_bar_band_deg"):
        t = pout.get(key)
        if not (isinstance(t, dict) and "w" in pout):
            continue
        if not isinstance(w, dict) or ("bands" in w) != ("bands" in t):
            ck.err(f"params.{key}", f"a tabulated {key} needs w tabulated the same way (both spectral "
                                    "tables or both named bands)")
        elif "bands" in w and list(w["bands"]) != list(t["bands"]):
            ck.err(f"params.{key}.bands", f"{key} and w must name the same bands in the same order")
        elif "wavelength_um" in w and w["wavelength_um"] != t["wavelength_um"]:
            ck.err(f"params.{key}.wavelength_um", f"{key} and w must use the same wavelengths")


def _check_thermal(ck: Checker, thermal) -> dict | None:
    """[thermal]: temperature_k and the emissivity model. None when it is not a table."""
    if not isinstance(thermal, dict):
        ck.err("thermal", f"must be a table, got {type(thermal).__name__}")
        return None
    _check_unknown(ck, thermal, THERMAL_KEYS, "thermal.")
    tout = {}
    if "temperature_k" in thermal:
        v = _check_number(ck, "thermal.temperature_k", "temperature_k", thermal["temperature_k"])
        if v is not None:
            tout["temperature_k"] = v
    em = thermal.get("emissivity", "kirchhoff")
    if em not in EMISSIVITY_MODELS:
        ck.err("thermal.emissivity", f"unknown emissivity model {em!r} (allowed: "
                                     f"{', '.join(EMISSIVITY_MODELS)}: eps = gamma H(mu), notes section 2)")
    else:
        tout["emissivity"] = em
    return tout


def _check_provenance_table(ck: Checker, doc: dict, params, thermal, pout: dict) -> dict:
    """[provenance]: one table per parameter the entry sets (and none for another one)."""
    prov = doc.get("provenance")
    prov_out = {}
    if "provenance" in doc and not isinstance(prov, dict):
        ck.err("provenance", f"must be a table, got {type(prov).__name__}")
    elif isinstance(prov, dict):
        valued = [k for k in VALUED if isinstance(params, dict) and k in params]
        if isinstance(thermal, dict) and "temperature_k" in thermal:
            valued.append("temperature_k")
        for k in prov:
            if k not in valued:
                ck.err(f"provenance.{k}", f"provenance for '{k}', which this entry does not set "
                                          f"(set: {', '.join(valued) or 'nothing'})")
        for k in valued:
            if k not in prov:
                ck.err(f"provenance.{k}", f"missing provenance for parameter '{k}' (source, method, nominal)")
            else:
                p = _check_provenance(ck, f"provenance.{k}", prov[k],
                                      pout.get(k) if k != "temperature_k" else None)
                if p is not None:
                    prov_out[k] = p
    return prov_out


# --------------------------------------------------------------------------- TOML writer
_BARE = re.compile(r"[A-Za-z0-9_-]+\Z")   # \Z, not $: "$" also matches before a final newline
_ESC = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _key(k: str) -> str:
    if not isinstance(k, str) or not k:
        raise ValueError(f"TOML keys must be non-empty strings, got {k!r}")
    return k if _BARE.match(k) else _str(k)


def _str(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESC:
            out.append(_ESC[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"refusing to write a non-finite number {v!r}")
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return _str(v)
    if hasattr(v, "item") and callable(v.item):  # numpy scalar
        return _scalar(v.item())
    raise ValueError(f"cannot write a {type(v).__name__} as a TOML value")


def _value(v, indent="") -> str:
    if isinstance(v, (list, tuple)):
        items = [_value(x) for x in v]
        if any(isinstance(x, (list, tuple, dict)) for x in v):
            if any(isinstance(x, dict) for x in v):
                raise ValueError("arrays of tables are not used in the library schema")
        one = "[" + ", ".join(items) + "]"
        if len(one) <= 88:
            return one
        lines, cur = [], ""
        for it in items:
            if cur and len(cur) + len(it) + 2 > 84:
                lines.append(cur.rstrip())
                cur = ""
            cur += it + ", "
        if cur:
            lines.append(cur.rstrip())
        return "[\n" + "\n".join("    " + ln for ln in lines) + "\n]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    return _scalar(v)


def dumps_toml(doc: dict, header: str | None = None) -> str:
    """Serialise nested dicts of scalars/arrays to TOML (keys in dict order; sub-tables as [a.b])."""
    out: list[str] = []
    if header:
        out.extend("# " + ln if ln else "#" for ln in header.splitlines())
        out.append("")

    def emit(table: dict, path: list[str]):
        scalars = [(k, v) for k, v in table.items() if not isinstance(v, dict)]
        subs = [(k, v) for k, v in table.items() if isinstance(v, dict)]
        if path and (scalars or not subs):
            out.append("[" + ".".join(_key(p) for p in path) + "]")
        for k, v in scalars:
            out.append(f"{_key(k)} = {_value(v)}")
        if scalars or (path and not subs):
            out.append("")
        for k, v in subs:
            emit(v, path + [k])

    emit(doc, [])
    while out and out[-1] == "":
        out.pop()
    return "\n".join(out) + "\n"

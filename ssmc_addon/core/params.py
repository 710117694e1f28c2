"""Hapke-Shepard material parameters (paper Eq. 2 + Hapke 1984 roughness), validated.

`HapkeParams` is a frozen dataclass. Per-band fields are float64 arrays of shape (nb,) (read-only);
the band axis is the last axis of every result (docs/architecture.md). Bounds (each violation raises
`SSMCInputError(field=...)` naming the parameter, the value and the bound):

| field | meaning (unit) | bound | default |
|---|---|---|---|
| w | single-scattering albedo, per band | 0 <= w <= 1 | required |
| b0 | opposition amplitude, per band | b0 >= 0 | None -> exp(-w/2) (paper Eq. 2 text) |
| h | opposition width (dimensionless) | h >= 0 (h = 0: no opposition effect) | required |
| phase | "hg1" (paper, xi) or "dhg" (Hapke 2012, b and c) | | "hg1" |
| xi | paper's asymmetry, > 0 forward, per band | -1 < xi < 1 | 0 |
| b, c | double Henyey-Greenstein, per band | 0 <= b < 1, -1 <= c <= 1 | |
| theta_bar_deg | Hapke 1984 mean slope angle (deg) | 0 <= tb <= 60 | 0 (paper) |
| n | real refractive index, per band | 1 <= n <= 10 | 1.5 |
| s | Shepard smoothness | 0 <= s <= 1e12, or None (no specular term) | None |
| specular_norm | "paper" (P = exp(-s tan theta)) or "normalised" | | "paper" |
| specular_masking | "smith" (bounded, default) or "paper" (1/mu, floored) | | "smith" |
| temperature_k | surface temperature (K) | T > 0, or None (no thermal term) | None |
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numpy as np

from ..errors import SSMCInputError

__all__ = ["HapkeParams", "PHASE_MODELS", "SPECULAR_NORMS", "SPECULAR_MASKINGS", "THETA_BAR_MAX_DEG"]

PHASE_MODELS = ("hg1", "dhg")
SPECULAR_NORMS = ("paper", "normalised")
SPECULAR_MASKINGS = ("smith", "paper")
THETA_BAR_MAX_DEG = 60.0  # Hapke 1984 is stated (and tested here) for mean slopes up to 60 deg
N_MAX = 10.0
S_MAX = 1e12  # Shepard smoothness: exp(-1e12 tan theta) is a mirror lobe ~6e-11 deg wide, still finite

# Keys accepted by from_dict (the `--params` JSON form of issue #3) -> field names.
_ALIASES = {
    "w": "w", "b0": "b0", "h": "h", "phase": "phase", "xi": "xi", "b": "b", "c": "c",
    "theta_bar": "theta_bar_deg", "theta_bar_deg": "theta_bar_deg", "n": "n", "s": "s",
    "specular_norm": "specular_norm", "specular_masking": "specular_masking",
    "temperature": "temperature_k", "temperature_k": "temperature_k",
}


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class HapkeParams:
    """One material's Hapke-Shepard parameters (see the module table for units and bounds)."""

    w: np.ndarray
    h: float
    b0: np.ndarray | None = None
    phase: str = "hg1"
    xi: np.ndarray | None = None
    b: np.ndarray | None = None
    c: np.ndarray | None = None
    theta_bar_deg: float = 0.0
    n: np.ndarray | float = 1.5
    s: float | None = None
    specular_norm: str = "paper"
    specular_masking: str = "smith"
    temperature_k: float | None = None

    # ---------------------------------------------------------------- construction / validation
    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        w = _band_array(self.w, "w", None)
        nb = w.shape[0]
        _check(w, "w", lo=0.0, hi=1.0)
        set_("w", _ro(w))
        if self.b0 is not None:
            b0 = _band_array(self.b0, "b0", nb)
            _check(b0, "b0", lo=0.0)
            set_("b0", _ro(b0))
        set_("h", _scalar(self.h, "h", lo=0.0))
        if self.phase not in PHASE_MODELS:
            raise SSMCInputError(f"phase model {self.phase!r} is not one of {', '.join(PHASE_MODELS)}",
                                 field="phase")
        if self.phase == "hg1":
            if self.b is not None or self.c is not None:
                raise SSMCInputError("give either xi (paper phase function) or b and c (double HG), not both",
                                     field="b" if self.b is not None else "c")
            xi = _band_array(0.0 if self.xi is None else self.xi, "xi", nb)
            _check(xi, "xi", lo=-1.0, hi=1.0, lo_open=True, hi_open=True)
            set_("xi", _ro(xi))
        else:
            if self.xi is not None:
                raise SSMCInputError("give either xi (paper phase function) or b and c (double HG), not both",
                                     field="xi")
            for name in ("b", "c"):
                if getattr(self, name) is None:
                    raise SSMCInputError("the double Henyey-Greenstein phase function needs both b and c",
                                         field=name)
            bb = _band_array(self.b, "b", nb)
            cc = _band_array(self.c, "c", nb)
            _check(bb, "b", lo=0.0, hi=1.0, hi_open=True)
            _check(cc, "c", lo=-1.0, hi=1.0)
            set_("b", _ro(bb))
            set_("c", _ro(cc))
        set_("theta_bar_deg", _scalar(self.theta_bar_deg, "theta_bar", lo=0.0, hi=THETA_BAR_MAX_DEG))
        n = _band_array(self.n, "n", nb)
        _check(n, "n", lo=1.0, hi=N_MAX)
        set_("n", _ro(n))
        if self.s is not None:
            set_("s", _scalar(self.s, "s", lo=0.0, hi=S_MAX))
        if self.specular_norm == "normalized":
            set_("specular_norm", "normalised")
        if self.specular_norm not in SPECULAR_NORMS:
            raise SSMCInputError(f"specular_norm {self.specular_norm!r} is not one of {', '.join(SPECULAR_NORMS)}",
                                 field="specular_norm")
        if self.specular_masking not in SPECULAR_MASKINGS:
            raise SSMCInputError(
                f"specular_masking {self.specular_masking!r} is not one of {', '.join(SPECULAR_MASKINGS)}",
                field="specular_masking")
        if self.temperature_k is not None:
            set_("temperature_k", _scalar(self.temperature_k, "temperature", lo=0.0, lo_open=True))

    # ---------------------------------------------------------------- derived
    @property
    def nbands(self) -> int:
        return int(self.w.shape[0])

    @property
    def b0_effective(self) -> np.ndarray:
        """b0 per band; the paper's default exp(-w/2) where the material gives none (paper Eq. 2 text)."""
        return self.b0 if self.b0 is not None else np.exp(-self.w / 2.0)

    @property
    def theta_bar(self) -> float:
        """Mean slope angle in radians."""
        return math.radians(self.theta_bar_deg)

    def replace(self, **changes) -> "HapkeParams":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------- (de)serialisation
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], nbands: int | None = None, *, file=None, entry=None) -> "HapkeParams":
        """Build from the `--params` JSON form, e.g.
        ``{"w": [0.6, 0.3], "b0": 1.0, "h": 0.06, "xi": -0.3, "theta_bar": 0, "n": 1.5, "s": 5}``.

        w, b0, xi, b, c, n: a number or one value per band; with `nbands` a scalar is repeated
        and a list must have that length. theta_bar in degrees, temperature in kelvin.
        Unknown keys are errors (a misspelt key must not be silently ignored).
        """
        if not isinstance(d, Mapping):
            raise SSMCInputError(f"parameters must be a JSON object / mapping, got {type(d).__name__}",
                                 file=file, entry=entry)
        kw: dict[str, Any] = {}
        for key, val in d.items():
            name = _ALIASES.get(key)
            if name is None:
                raise SSMCInputError(f"unknown parameter {key!r}; known: {', '.join(sorted(_ALIASES))}",
                                     file=file, entry=entry, field=str(key))
            if name in kw:
                raise SSMCInputError(f"parameter given twice (as {key!r} and an alias)",
                                     file=file, entry=entry, field=str(key))
            kw[name] = val
        if "w" not in kw:
            raise SSMCInputError("missing required parameter w (single-scattering albedo)",
                                 file=file, entry=entry, field="w")
        if "h" not in kw:
            raise SSMCInputError("missing required parameter h (opposition width; 0 = no opposition)",
                                 file=file, entry=entry, field="h")
        if "phase" not in kw:
            kw["phase"] = "dhg" if ("b" in kw or "c" in kw) else "hg1"
        w = kw["w"]
        if nbands is not None:
            wa = np.atleast_1d(np.asarray(_numeric(w, "w", file, entry), dtype=np.float64))
            if wa.ndim != 1:
                raise SSMCInputError("w must be a number or a list of numbers", file=file, entry=entry, field="w")
            if wa.shape[0] == 1:
                wa = np.repeat(wa, nbands)
            elif wa.shape[0] != nbands:
                raise SSMCInputError(f"w has {wa.shape[0]} values but {nbands} bands are used",
                                     file=file, entry=entry, field="w")
            kw["w"] = wa
        for k in ("w", "b0", "xi", "b", "c", "n", "h", "theta_bar_deg", "s", "temperature_k"):
            if k in kw and kw[k] is not None:
                kw[k] = _numeric(kw[k], k, file, entry)
        try:
            return cls(**kw)
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, file=file, entry=entry, field=exc.field) from None

    def to_dict(self) -> dict:
        """JSON-ready dict in the from_dict form (round-trips)."""
        out: dict[str, Any] = {"w": self.w.tolist(), "h": self.h, "phase": self.phase}
        if self.b0 is not None:
            out["b0"] = self.b0.tolist()
        if self.phase == "hg1":
            out["xi"] = self.xi.tolist()
        else:
            out["b"] = self.b.tolist()
            out["c"] = self.c.tolist()
        out["theta_bar"] = self.theta_bar_deg
        out["n"] = self.n.tolist()
        if self.s is not None:
            out["s"] = self.s
        out["specular_norm"] = self.specular_norm
        out["specular_masking"] = self.specular_masking
        if self.temperature_k is not None:
            out["temperature"] = self.temperature_k
        return out

    # ---------------------------------------------------------------- equality (arrays inside)
    def _key(self):
        def k(v):
            return None if v is None else (tuple(np.ravel(v).tolist()) if isinstance(v, np.ndarray) else v)
        return tuple(k(getattr(self, f.name)) for f in dataclasses.fields(self))

    def __eq__(self, other):
        return isinstance(other, HapkeParams) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())


# -------------------------------------------------------------------- helpers
def _numeric(v, name, file=None, entry=None):
    """Reject strings/bools/None inside numeric fields (JSON is parsed, values checked)."""
    items = v if isinstance(v, (list, tuple)) else [v]
    for it in items:
        if isinstance(it, bool) or not isinstance(it, (int, float, np.floating, np.integer)):
            if isinstance(it, np.ndarray):
                continue
            raise SSMCInputError(f"expected a number, got {it!r}", file=file, entry=entry, field=_pub(name))
    return v


def _pub(name: str) -> str:
    return {"theta_bar_deg": "theta_bar", "temperature_k": "temperature"}.get(name, name)


def _band_array(v, name: str, nb: int | None) -> np.ndarray:
    try:
        a = np.atleast_1d(np.asarray(v, dtype=np.float64))
    except (TypeError, ValueError):
        raise SSMCInputError(f"expected a number or a list of numbers, got {v!r}", field=_pub(name)) from None
    if a.ndim != 1 or a.shape[0] == 0:
        raise SSMCInputError(f"expected a number or a non-empty list of numbers, got shape {a.shape}",
                             field=_pub(name))
    if nb is not None:
        if a.shape[0] == 1:
            a = np.repeat(a, nb)
        elif a.shape[0] != nb:
            raise SSMCInputError(f"has {a.shape[0]} values but w has {nb} bands", field=_pub(name))
    return a


def _check(a: np.ndarray, name: str, lo=None, hi=None, lo_open=False, hi_open=False):
    name = _pub(name)
    for k, v in enumerate(np.asarray(a, dtype=np.float64).ravel().tolist()):
        where = f"{name}[{k}]" if np.size(a) > 1 else name
        if not math.isfinite(v):
            raise SSMCInputError(f"{where} = {v!r} is not a finite number", field=name)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise SSMCInputError(f"{where} = {v!r} is below its bound ({'>' if lo_open else '>='} {lo})", field=name)
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise SSMCInputError(f"{where} = {v!r} is above its bound ({'<' if hi_open else '<='} {hi})", field=name)


def _scalar(v, name, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise SSMCInputError(f"expected a number, got {v!r}", field=_pub(name)) from None
    if a.size != 1:
        raise SSMCInputError(f"expected one number (not per band), got {v!r}", field=_pub(name))
    f = float(a.reshape(()))
    _check(np.array([f]), name, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open)
    return f

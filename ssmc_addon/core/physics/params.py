"""Hapke-Shepard material parameters (paper Eq. 2 + Hapke 1984 roughness), validated.

`HapkeParams` is a frozen dataclass. Per-band fields are float64 arrays of shape (nb,) (read-only);
the band axis is the last axis of every result (docs/architecture.md). Units, bounds, choices and
defaults are declared once in `core.physics.paramspec` (the table is printed in docs/library.md); each
violation raises `SSMCInputError(field=...)` naming the parameter, the value and the bound.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numpy as np

from ...errors import SSMCInputError
from . import paramspec
from .paramspec import PARAMS

__all__ = ["HapkeParams", "PHASE_MODELS", "SPECULAR_NORMS", "SPECULAR_MASKINGS", "THETA_BAR_MAX_DEG"]

# derived from core.physics.paramspec (declared there once)
PHASE_MODELS = paramspec.choices("phase")
SPECULAR_NORMS = paramspec.choices("specular_norm")
SPECULAR_MASKINGS = paramspec.choices("specular_masking")
THETA_BAR_MAX_DEG = paramspec.bound("theta_bar_deg").hi
N_MAX = paramspec.bound("n").hi
S_MAX = paramspec.bound("s").hi

# Keys accepted by from_dict (the `--params` JSON form of issue #3) -> field names.
_ALIASES = paramspec.aliases()
_PUBLIC = {s.name: s.public for s in PARAMS.values()}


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
    phase: str = PARAMS["phase"].default
    xi: np.ndarray | None = None
    b: np.ndarray | None = None
    c: np.ndarray | None = None
    theta_bar_deg: float = PARAMS["theta_bar_deg"].default
    theta_bar_band_deg: np.ndarray | None = None
    n: np.ndarray | float = PARAMS["n"].default
    s: float | None = None
    specular_norm: str = PARAMS["specular_norm"].default
    specular_masking: str = PARAMS["specular_masking"].default
    temperature_k: float | None = None

    # ---------------------------------------------------------------- construction / validation
    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        w = _band_array(self.w, "w", None)
        nb = w.shape[0]
        _check(w, "w", **_bound("w"))
        set_("w", _ro(w))
        if self.b0 is not None:
            b0 = _band_array(self.b0, "b0", nb)
            _check(b0, "b0", **_bound("b0"))
            set_("b0", _ro(b0))
        set_("h", _scalar(self.h, "h", **_bound("h")))
        if self.phase not in PHASE_MODELS:
            raise SSMCInputError(f"phase model {self.phase!r} is not one of {', '.join(PHASE_MODELS)}",
                                 field="phase")
        mine = paramspec.phase_params(self.phase)
        others = [n for ph in PHASE_MODELS if ph != self.phase for n in paramspec.phase_params(ph)]
        given = [n for n in others if getattr(self, n) is not None]
        if given:
            raise SSMCInputError("give either xi (paper phase function) or b and c (double HG), not both",
                                 field=given[0])
        for name in mine:
            if getattr(self, name) is None and PARAMS[name].default is None:
                raise SSMCInputError(f"the {PARAMS['phase'].choice_docs[self.phase][1]} phase function "
                                     f"needs both {' and '.join(mine)}", field=name)
        for name in mine:
            v = getattr(self, name)
            a = _band_array(PARAMS[name].default if v is None else v, name, nb)
            _check(a, name, **_bound(name))
            set_(name, _ro(a))
        set_("theta_bar_deg", _scalar(self.theta_bar_deg, "theta_bar", **_bound("theta_bar_deg")))
        if self.theta_bar_band_deg is not None:
            tbb = _band_array(self.theta_bar_band_deg, "theta_bar_band_deg", nb)
            _check(tbb, "theta_bar_band_deg", **_bound("theta_bar_band_deg"))
            set_("theta_bar_band_deg", _ro(tbb))
        n = _band_array(self.n, "n", nb)
        _check(n, "n", **_bound("n"))
        set_("n", _ro(n))
        if self.s is not None:
            set_("s", _scalar(self.s, "s", **_bound("s")))
        for name in ("specular_norm", "specular_masking"):
            spec = PARAMS[name]
            v = getattr(self, name)
            if isinstance(v, str) and v in spec.choice_aliases:
                v = spec.choice_aliases[v]
                set_(name, v)
            if v not in spec.choices:
                raise SSMCInputError(f"{name} {v!r} is not one of {', '.join(spec.choices)}", field=name)
        if self.temperature_k is not None:
            set_("temperature_k", _scalar(self.temperature_k, "temperature", **_bound("temperature_k")))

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
        """Mean slope angle in radians (the one value; theta_bar_band_deg, where given, replaces it
        band by band: `band_groups`)."""
        return math.radians(self.theta_bar_deg)

    @property
    def theta_bar_per_band(self) -> np.ndarray:
        """(nb,) mean slope angle (deg) of each band: theta_bar_band_deg, or theta_bar_deg in every band."""
        if self.theta_bar_band_deg is None:
            return np.full(self.nbands, self.theta_bar_deg)
        return np.asarray(self.theta_bar_band_deg, dtype=np.float64)

    @property
    def uniform_theta_bar(self) -> bool:
        """True when one mean slope holds in every band (no per-band table, or a constant one)."""
        t = self.theta_bar_band_deg
        return t is None or bool(np.all(t == t[0]))

    def bands_subset(self, idx) -> "HapkeParams":
        """The material restricted to the bands `idx` (indices; every per-band field sliced, the
        per-band roughness kept)."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        ch = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray) and v.ndim == 1 and v.shape[0] == self.nbands:
                ch[f.name] = v[idx]
        return dataclasses.replace(self, **ch)

    def band_groups(self) -> list:
        """[(band indices, HapkeParams of those bands with one theta_bar_deg)]: the bands grouped by
        their mean slope (theta_bar_per_band), each group a material of the usual one-roughness kind
        (theta_bar_band_deg None). One group, the material itself, when the roughness is uniform."""
        if self.theta_bar_band_deg is None:
            return [(np.arange(self.nbands), self)]
        tb = self.theta_bar_per_band
        out = []
        for v in dict.fromkeys(tb.tolist()):
            idx = np.flatnonzero(tb == v)
            sub = self.bands_subset(idx)
            out.append((idx, dataclasses.replace(sub, theta_bar_deg=float(v), theta_bar_band_deg=None)))
        return out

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
            # the phase function whose parameters are given (b, c -> "dhg"), else the default
            kw["phase"] = next((ph for ph in PHASE_MODELS if ph != PARAMS["phase"].default
                                and any(k in kw for k in paramspec.phase_params(ph))), PARAMS["phase"].default)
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
        for k in ("w", "b0", "xi", "b", "c", "n", "h", "theta_bar_deg", "theta_bar_band_deg", "s", "temperature_k"):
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
        for name in paramspec.phase_params(self.phase):
            out[name] = getattr(self, name).tolist()
        out["theta_bar"] = self.theta_bar_deg
        if self.theta_bar_band_deg is not None:
            out["theta_bar_band"] = self.theta_bar_band_deg.tolist()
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
    return _PUBLIC.get(name, name)


def _bound(name: str) -> dict:
    """Keyword arguments of _check / _scalar for the declared bound of `name` (core.physics.paramspec)."""
    b = paramspec.bound(name)
    return dict(lo=b.lo, hi=b.hi, lo_open=b.lo_open, hi_open=b.hi_open)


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

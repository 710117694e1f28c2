"""Goodness of fit per pixel and the "unexplained" label (issue #28 item 4; bpy-free).

A step applied to the classifier's candidates and output (core.classification.classify), not a change to it.
Per pixel p and candidate c the model radiance m_c(p) is core.classification.classify.predict_hapke's (the
render's band kernel at the pixel's geometry). The residual's covariance is

    V_c(p) = diag(v_b(m_cb))  +  D(p) S_c D(p),     D_b(p) = T_b (J_b cos i vis + E_sky,b V_d) / pi,

v_b the image's sensor noise variance (core.classification.classify._noise_variance: the noise model, or --snr)
and S_c the candidate's own spread: the covariance (nb x nb, reflectance factor squared) of its
pixels about its model, which an entry learned from the image carries (core.fit.imagefit: the pooled
within-bin covariance of the training pixels; D converts a reflectance-factor spread into
radiance at that pixel). A library entry without one has S_c = 0 (sensor noise only).

    chi2_c(p) = r^T V_c^-1 r,  r = y(p) - m_c(p)           (noise-normalised residual)
    NLL_c(p)  = 1/2 [chi2_c(p) + ln det V_c(p)]

The label is the least NLL's candidate (equal priors). If the model were right the best
candidate's chi2 would follow a chi-square distribution with nb degrees of freedom (no parameter
is fitted per pixel); where it exceeds chi2_crit = the (1 - p_value) quantile (scipy.stats.chi2),
the pixel is "unexplained" (label UNEXPLAINED): no candidate fits at that p-value.

Confidence with a reject hypothesis: the posterior of the label among the candidates and an
"unexplained" alternative whose likelihood is the best candidate's at chi2 = chi2_crit
(NLL_rej = NLL_best + (chi2_crit - chi2_best) / 2):

    confidence = sum_{c in label} e^{-NLL_c} / (sum_c e^{-NLL_c} + e^{-NLL_rej}),

so a pixel that fits well keeps the classifier's confidence, one at the threshold has at most
1/2 and one far beyond it ~0; an unexplained pixel's confidence is the reject hypothesis's own
posterior. p_value 1e-3 by default (the issue's), stated in every output.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...errors import SSMCInputError

#: default p-value of the "unexplained" test
P_VALUE = 1.0e-3
#: the label of a pixel no candidate explains at the p-value (SSMC codes are 1..32767; NODATA -1)
UNEXPLAINED = -2
#: pixel x candidate x band x band values per chunk
CHUNK_ELEMENTS = 1 << 21
#: entry classes never offered as default candidates for imagery (the project's test materials)
SYNTHETIC_CLASSES = ("synthetic",)


def check_p_value(p, *, field="--p-value") -> float:
    from .classify_inputs import Num, number
    return number(p, Num(0.0, 1.0, lo_open=True, hi_open=True), file=None, field=field)


def chi2_threshold(p_value, dof) -> float:
    """chi2_crit: P(chi-square(dof) > chi2_crit) = p_value."""
    from scipy.stats import chi2
    return float(chi2.isf(float(p_value), int(dof)))


def imagery_candidates(lib, bands, codes=None):
    """core.classification.classify.candidates_from_library for a real image: without `codes`, every entry that
    resamples to the bands except the synthetic test materials (class in SYNTHETIC_CLASSES);
    `codes` given explicitly are taken as they are. Returns (Candidates, skipped, excluded)."""
    from .classify import candidates_from_library
    if codes is not None:
        c, skipped = candidates_from_library(lib, bands, codes)
        return c, skipped, []
    excluded = [int(e) for e in lib.codes() if lib.get(e).klass in SYNTHETIC_CLASSES]
    keep = [int(e) for e in lib.codes() if int(e) not in excluded]
    skipped = []
    ok = []
    for c in keep:
        try:
            lib.get(c).params(bands)
        except SSMCInputError as exc:
            skipped.append((c, exc.message))
            continue
        ok.append(c)
    if len(ok) < 2:
        raise SSMCInputError(f"fewer than 2 library entries (besides the synthetic test materials) cover the "
                             f"image's bands: {ok}; skipped: {skipped}"[:400], field="--codes")
    cands, _ = candidates_from_library(lib, bands, ok)
    return cands, skipped, excluded


@dataclass
class Checked:
    """The reject-aware classification: label (ny, nx) int64 (code, UNEXPLAINED or NODATA),
    best_code (least NLL, before the reject), confidence (module doc), chi2 of the best code and
    its p (chi-square survival with dof bands), the threshold, p_value, dof."""
    label: np.ndarray
    best_code: np.ndarray
    confidence: np.ndarray
    chi2: np.ndarray
    p: np.ndarray
    chi2_crit: float
    p_value: float
    dof: int
    codes: list
    spread_codes: list = field(default_factory=list)

    def summary(self, valid) -> dict:
        v = np.asarray(valid)
        n = int(v.sum())
        lab = self.label[v]
        counts = {int(c): int(k) for c, k in zip(*np.unique(lab, return_counts=True))}
        return {"p_value": self.p_value, "dof": self.dof, "chi2_crit": self.chi2_crit,
                "unexplained_label": UNEXPLAINED, "pixels": n,
                "unexplained_fraction": float(np.mean(lab == UNEXPLAINED)) if n else float("nan"),
                "chi2_median": float(np.nanmedian(self.chi2[v])) if n else float("nan"),
                "label_counts": counts, "candidates_with_spread": list(self.spread_codes)}


def _radiance_per_reff(img, idx):
    """(n, nb) D_b: radiance (W m^-2 sr^-1 um^-1) per unit reflectance factor at the pixels."""
    mu0 = np.cos(np.radians(img.incidence_deg.reshape(-1)[idx].astype(np.float64)))
    vis = img.sun_visibility.reshape(-1)[idx].astype(np.float64)
    vd = img.sky_view.reshape(-1)[idx].astype(np.float64)
    return img.transmittance * (img.direct * (np.clip(mu0, 0, 1) * vis)[:, None] + img.sky * vd[:, None]) / math.pi


def chunk_nll(img, cands, idx, *, spread=None, snr=None, tables=None):
    """(nll, chi2) (n, ncand) at the flat pixel indices `idx` (module doc). spread: {code: (nb,
    nb) covariance of the reflectance factor} for the candidates that carry one."""
    from .classify import _noise_variance, predict_hapke
    nb = len(img.bands)
    m = predict_hapke(img, cands, idx, tables)                             # (n, nc, nb)
    y = img.radiance.reshape(-1, nb)[idx].astype(np.float64)
    v = _noise_variance(img, m, snr)                                       # (n, nc, nb)
    r = y[:, None, :] - m
    chi2 = np.sum(r * r / v, axis=-1)
    logdet = np.sum(np.log(v), axis=-1)
    if spread:
        D = _radiance_per_reff(img, idx)                                   # (n, nb)
        for j, c in enumerate(cands.codes):
            S = spread.get(c)
            if S is None:
                continue
            V = D[:, :, None] * np.asarray(S, np.float64)[None] * D[:, None, :]
            V[:, np.arange(nb), np.arange(nb)] += v[:, j]
            L = np.linalg.cholesky(V)
            z = np.linalg.solve(L, r[:, j, :, None])[..., 0]
            chi2[:, j] = np.sum(z * z, axis=-1)
            logdet[:, j] = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return 0.5 * (chi2 + logdet), chi2


def _with_reject(s_label, s_all, chi2_best, crit, bad):
    """Posterior of the label (s_label / (s_all + w_rej)) or, where `bad`, of the reject
    hypothesis (w_rej / (s_all + w_rej)); weights relative to the best candidate's (1), w_rej =
    exp((chi2_best - crit) / 2) computed without overflow."""
    lr = 0.5 * (np.asarray(chi2_best, np.float64) - crit)          # ln w_rej
    with np.errstate(over="ignore"):
        good = s_label / (s_all + np.exp(np.minimum(lr, 700.0)))
        rej = 1.0 / (1.0 + s_all * np.exp(-np.maximum(lr, -700.0)))
    return np.where(bad, rej, good).astype(np.float32)


def _sky_tables(img, cands):
    from .classify import _sky_tables as st
    return st(cands, img.h_function) if np.any(img.sky > 0) else None


def classify_checked(img, cands, *, spread=None, p_value=P_VALUE, snr=None, progress=None,
                     chunk_elements=CHUNK_ELEMENTS) -> Checked:
    """Classify every valid pixel with the candidates' own spread in the likelihood, with chi2,
    the unexplained label and the reject-aware confidence (module doc)."""
    p_value = check_p_value(p_value, field="p_value")
    nb = len(img.bands)
    crit = chi2_threshold(p_value, nb)
    ny, nx = img.shape
    codes = np.asarray(cands.codes, np.int64)
    label = np.full(ny * nx, -1, np.int64)
    best = np.full(ny * nx, -1, np.int64)
    conf = np.full(ny * nx, np.nan, np.float32)
    chi = np.full(ny * nx, np.nan, np.float32)
    vidx = np.flatnonzero(img.valid.reshape(-1))
    tables = _sky_tables(img, cands)
    step = max(1, int(chunk_elements // max(1, len(codes) * nb * nb)))
    for k0 in range(0, vidx.size, step):
        idx = vidx[k0:k0 + step]
        q, c2 = chunk_nll(img, cands, idx, spread=spread, snr=snr, tables=tables)
        j = np.argmin(q, axis=1)
        rows = np.arange(idx.size)
        qmin, cb = q[rows, j], c2[rows, j]
        w = np.exp(-(q - qmin[:, None]))
        s_all = np.sum(w, axis=1)
        bad = cb > crit
        conf[idx] = _with_reject(np.ones(idx.size), s_all, cb, crit, bad)
        label[idx] = np.where(bad, UNEXPLAINED, codes[j])
        best[idx] = codes[j]
        chi[idx] = cb.astype(np.float32)
        if progress is not None:
            progress(min(1.0, (k0 + idx.size) / max(1, vidx.size)), f"chi-square: {k0 + idx.size:,}/{vidx.size:,} px")
    from scipy.stats import chi2 as _chi2
    pv = np.where(np.isfinite(chi), _chi2.sf(np.nan_to_num(chi, nan=0.0), nb), np.nan).astype(np.float32)
    return Checked(label=label.reshape(ny, nx), best_code=best.reshape(ny, nx), confidence=conf.reshape(ny, nx),
                   chi2=chi.reshape(ny, nx), p=pv.reshape(ny, nx), chi2_crit=crit, p_value=p_value, dof=nb,
                   codes=list(cands.codes), spread_codes=sorted(int(c) for c in (spread or {})))


def goodness_of_fit(img, cands, result, *, spread=None, p_value=P_VALUE, snr=None,
                    chunk_elements=CHUNK_ELEMENTS) -> Checked:
    """The same test applied to core.classification.classify.classify's Result: chi2 of its best code per pixel,
    its labels (codes or confusable-group labels) kept where chi2 <= chi2_crit and UNEXPLAINED
    beyond, and its confidence recomputed with the reject hypothesis (module doc; a group label's
    confidence sums its members)."""
    from .classify import NODATA
    p_value = check_p_value(p_value, field="p_value")
    nb = len(img.bands)
    crit = chi2_threshold(p_value, nb)
    codes = np.asarray(cands.codes, np.int64)
    lab_of = np.array([result.label_of(int(c)) for c in codes], np.int64)
    pos = {int(c): k for k, c in enumerate(codes)}
    ny, nx = img.shape
    lab_in = result.label.reshape(-1)
    best_in = result.best_code.reshape(-1)
    label = lab_in.copy()
    conf = np.full(ny * nx, np.nan, np.float32)
    chi = np.full(ny * nx, np.nan, np.float32)
    vidx = np.flatnonzero((best_in != NODATA) & img.valid.reshape(-1))
    tables = _sky_tables(img, cands)
    step = max(1, int(chunk_elements // max(1, len(codes) * nb * nb)))
    for k0 in range(0, vidx.size, step):
        idx = vidx[k0:k0 + step]
        q, c2 = chunk_nll(img, cands, idx, spread=spread, snr=snr, tables=tables)
        j = np.array([pos[int(c)] for c in best_in[idx]], np.int64)
        rows = np.arange(idx.size)
        qb, cb = q[rows, j], c2[rows, j]
        w = np.exp(-(q - qb[:, None]))
        same = lab_of[None, :] == lab_in[idx][:, None]
        s_all = np.sum(w, axis=1)
        bad = cb > crit
        conf[idx] = _with_reject(np.sum(np.where(same, w, 0.0), axis=1), s_all, cb, crit, bad)
        label[idx] = np.where(bad, UNEXPLAINED, lab_in[idx])
        chi[idx] = cb.astype(np.float32)
    from scipy.stats import chi2 as _chi2
    pv = np.where(np.isfinite(chi), _chi2.sf(np.nan_to_num(chi, nan=0.0), nb), np.nan).astype(np.float32)
    return Checked(label=label.reshape(ny, nx), best_code=result.best_code, confidence=conf.reshape(ny, nx),
                   chi2=chi.reshape(ny, nx), p=pv.reshape(ny, nx), chi2_crit=crit, p_value=p_value, dof=nb,
                   codes=list(cands.codes), spread_codes=sorted(int(c) for c in (spread or {})))

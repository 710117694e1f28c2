"""Intrinsic surface classification (issue #16; the paper's lower path, Fig. 6): from at-sensor
radiance images back to SSMC codes, per pixel, under a stated sensor noise model.

Forward model per pixel p and candidate code c (the render's own, core.render.bandkernel.band_radiance,
paper Eq. 2 with the sky and thermal terms), at the pixel's incidence i, emission e and relative
azimuth psi, sun visibility vis and sky-view factor V_d (W m^-2 sr^-1 um^-1):

    m_c(p) = T [ J r_c(i, e, psi) vis + E_sky q_c(mu) V_d + thermal ] + L_path.

Maximum likelihood under Gaussian noise with the variance of core.sensing.noise (var_b(m) at the model
radiance, so the log-determinant enters):

    NLL_c(p) = 1/2 sum_b [ (y_b - m_cb)^2 / v_b(m_cb) + ln v_b(m_cb) ].

Per pixel: the label with the largest posterior probability, that probability (the confidence:
the probability that the label is the pixel's majority class), the margin (NLL of the best pure
candidate outside the label minus that of the best one inside it) and P(mixed).

Mixed pixels (issue #25 item 22): besides the pure candidates, every pair (i, j) is a hypothesis,
the linear mixture m(a) = a m_i + (1 - a) m_j with the area fraction a uniform in [0, 1]; its
evidence is the likelihood integrated over a (Laplace: the variance fixed at the mixture radiance
of the weighted least-squares fraction, the Gaussian in a integrated exactly over [1/2, 1] and
[0, 1/2], mixture_log_evidence), and its posterior counts for the label of its majority class.
The priors of the pure candidates and of each pair's mixture are estimated from the image's
sample by EM (estimate_priors, decide_priors: empirical Bayes, no truth). classify(...,
mixtures=False) is the pure-candidate classifier with equal priors (before issue #25). Confusable groups: two candidates whose model signatures differ by
less than CONFUSABLE_D noise standard deviations (the median over the image's pixels of the
Mahalanobis distance sqrt(sum_b (m_i - m_j)^2 / v_b)) are joined (transitively) into one group;
a pixel whose best candidate is in a group gets the group's label (GROUP_LABEL_BASE + index, not a
guessed member). CONFUSABLE_D = 2: two equal-variance Gaussians that far apart are told apart by
ML with an error of Phi(-1) = 16 % each way.

Baseline (what the paper argues against): the same classifier assuming Lambertian reflectance on
flat ground: the candidate's predicted radiance is m_c = T A_c(mu0_flat) (J mu0_flat + E_sky) / pi
+ L_path with A_c the directional-hemispherical reflectance (albedo, core.physics.hapke) at the flat-ground
sun zenith, i.e. spectral matching of the reflectance factor pi (y - L_path) / T / (J mu0_flat +
E_sky), with no shadows, slopes or view angle. Second baseline: the spectral angle mapper
(classify_sam): the smallest angle between (y - L_path) / T and each candidate's ground radiance on
flat ground at nadir under the image's sun.

Vectorised in chunks of pixels (CHUNK_ELEMENTS pixel x candidate x band values at a time): the
working memory is bounded whatever the image size (the image and the output rasters themselves are
held whole).
"""
from __future__ import annotations

import math
import types
from dataclasses import dataclass, field

import numpy as np

from ...errors import SSMCInputError

#: Mahalanobis distance (noise sigmas) below which two candidates are a confusable group
CONFUSABLE_D = 2.0
#: labels >= this are confusable groups (SSMC codes are 0..32767)
GROUP_LABEL_BASE = 100000
NODATA = -1
#: pixel x candidate x band values per chunk (~10 float64 temporaries of this size: ~170 MB)
CHUNK_ELEMENTS = 1 << 21
#: pixels used to decide the confusable groups (a deterministic stride over the valid pixels)
GROUP_SAMPLE = 4096
#: variance of bands the image's noise model leaves noise-free: SNR 1e4 at J/pi (float32 rounding
#: of the EXR is ~6e-8 relative; a variance of zero would let one band decide alone)
NOISE_FREE_SNR = 1.0e4
#: pixel subsets of the accuracy report: flat nadir = normal within FLAT_DEG of vertical and
#: emission below NADIR_DEG; everything else is "sloped or oblique"
FLAT_DEG = 2.0
NADIR_DEG = 5.0
#: terrain slope classes of the accuracy report (deg from vertical, [lo, hi)): every view has pixels
#: in them, unlike the flat nadir subset (empty for any oblique view)
SLOPE_CLASSES_DEG = (0.0, 5.0, 15.0, 30.0, 90.0)
#: prior probability that a pixel is a two-class mixture (spread equally over the candidate pairs,
#: the area fraction uniform in [0, 1]); the pure candidates share the rest equally
MIXTURE_PRIOR = 0.2
#: confidence bins of the reliability table (summary.json): [lo, hi), the last closed
RELIABILITY_BINS = (0.0, 0.5, 0.8, 0.9, 0.95, 0.99, 0.999, 1.0)


@dataclass
class Image:
    """What the classifier needs per pixel, (ny, nx[, nb]) arrays: at-sensor radiance y (W m^-2
    sr^-1 um^-1), incidence/emission/azimuth (deg), sun visibility and sky-view factor (0..1),
    valid (bool); per band: direct J and sky E_sky (W m^-2 um^-1), transmittance T, path radiance;
    the noise model (core.sensing.noise.model_for's dict, or None), sun zenith (deg, flat ground), the
    H-function, the bands (core.physics.spectral.BandSet), optional normal Z, position X/Y (m) and the
    truth codes where the source has them."""
    radiance: np.ndarray
    incidence_deg: np.ndarray
    emission_deg: np.ndarray
    azimuth_deg: np.ndarray
    sun_visibility: np.ndarray
    sky_view: np.ndarray
    valid: np.ndarray
    bands: object
    direct: np.ndarray
    sky: np.ndarray
    transmittance: np.ndarray
    path_radiance: np.ndarray
    noise: dict | None
    sun_zenith_deg: float
    h_function: str = "exact"
    normal_z: np.ndarray | None = None
    position: np.ndarray | None = None
    truth: np.ndarray | None = None
    source: str | None = None
    meta: dict = field(default_factory=dict)
    meta_file: str | None = None           # the render.json read (read_render), for its errors

    @property
    def shape(self):
        return self.valid.shape


# --- the generic layout (read by core.classification.classify_read.read_generic) -----------------------------

GENERIC_FORMAT = "ssmc-classify-input/1"
#: horizon sectors of the generic layout's sun visibility and sky-view factor (core.terrain.skyview)
GENERIC_AZIMUTHS = 32


def terrain_geometry(dem, az, el, vz, vaz) -> dict:
    """Per-pixel geometry of an orthorectified image on the DEM grid (the generic layout's, also
    core.sensing.imagery's): sun azimuth az / elevation el and view zenith vz / azimuth vaz in RADIANS
    (azimuths clockwise from grid north). Returns to_sun, to_view (unit vectors east, north, up),
    the DEM's facet normals (core.terrain.skyview central differences on dem.pixel_size_m; a geographic
    DEM's with each row's own metric spacing, core.terrain.georef.geographic_normals), the sky-view
    factor and the sun visibility from the DEM's horizons (GENERIC_AZIMUTHS sectors; visible where
    the sun's elevation exceeds the horizon in its azimuth, linear between sectors), valid
    (finite elevation), local x, y (m) and the geometry layers (core.files.outputs.geometry_layers)."""
    from ..terrain import skyview
    from ..physics.geometry import sun_vector_rad, view_vector_rad
    from ..files.outputs import geometry_layers
    z = dem.elevation_m
    to_sun = sun_vector_rad(az, el)            # east, north, up (core.physics.geometry: the one definition)
    to_view = view_vector_rad(vz, vaz)
    spacing = tuple(abs(float(v)) for v in dem.pixel_size_m)
    if dem.geographic and "first_centre_src" in dem.georef:     # lon/lat posts: each row's own metres
        from ..terrain.georef import geographic_normals
        normals = geographic_normals(dem)
    else:
        normals = skyview.facet_normals(z, spacing)
    hz = skyview.horizon_angles(z, spacing, n_azimuth=GENERIC_AZIMUTHS)
    svf = skyview.view_factor(hz.angles, hz.azimuths, normals)
    # the horizon in the sun's azimuth: linear between the two sectors either side
    step = 2 * math.pi / hz.n_azimuth
    f = (az % (2 * math.pi)) / step
    k0 = int(math.floor(f)) % hz.n_azimuth
    t = f - math.floor(f)
    h_sun = (1 - t) * hz.angles[k0] + t * hz.angles[(k0 + 1) % hz.n_azimuth]
    vis = (el > np.nan_to_num(h_sun, nan=0.0)).astype(np.float32)
    valid = np.isfinite(z)
    x, y = dem.xy()
    pos = np.stack([x, y, np.nan_to_num(z)], -1)
    g = geometry_layers(normals, pos, to_sun, to_view=to_view, valid=valid)
    return {"to_sun": to_sun, "to_view": to_view, "normals": normals, "sky_view": svf, "sun_visibility": vis,
            "valid": valid, "x": x, "y": y, "layers": g}


# --- the classifier ---------------------------------------------------------------------------------

@dataclass
class Candidates:
    """Candidate materials: codes and their HapkeParams over the image's bands."""
    codes: list
    params: dict
    names: dict = field(default_factory=dict)


def candidates_from_library(lib, bands, codes=None) -> tuple[Candidates, list]:
    """Candidates for the bands from a core.materials.library.Library: `codes` (each must exist and resample
    to the bands, else SSMCInputError naming the code) or every entry that resamples (the others are
    returned as (code, reason) skipped)."""
    skipped = []
    out, names = {}, {}
    want = lib.codes() if codes is None else list(codes)
    for c in want:
        try:
            e = lib.get(c)
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, entry=str(c), field="--codes") from exc
        try:
            out[int(c)] = e.params(bands)
        except SSMCInputError as exc:
            if codes is not None:
                raise SSMCInputError(f"library entry {c} ({e.name}) cannot be resampled to the image's bands: "
                                     f"{exc.message}", entry=str(c), field="--codes") from exc
            skipped.append((int(c), exc.message))
            continue
        names[int(c)] = e.name
    if len(out) < 2:
        raise SSMCInputError(f"needs at least 2 candidate codes, got {sorted(out)}", field="--codes")
    return Candidates(codes=sorted(out), params=out, names=names), skipped


def check_radiance(img, snr=None):
    """Refuse an image with no valid pixel, or whose radiance in some band is negative beyond the
    noise: L < -NEGATIVE_SIGMAS sigma_b(L = 0) (the variance core.classification.classify uses, at L = 0) in any
    valid pixel: at-sensor radiance T L_ground + L_path is >= 0 (a negated image, a wrong
    offset). Names the band, the fraction of its valid pixels and the worst value."""
    from .classify_inputs import _RAD, NEGATIVE_SIGMAS
    names = list(img.bands.names)
    generic = (img.meta or {}).get("format") == GENERIC_FORMAT

    def where(b):
        return f"bands[{b}].file" if generic else f"radiance.{names[b]}"
    nvalid = int(img.valid.sum())
    if nvalid == 0:
        geo_ok = np.isfinite(img.incidence_deg) & np.isfinite(img.emission_deg)
        if not geo_ok.any():
            field = "dem" if generic else "geometry.incidence_deg"
            why = "the DEM has no valid sample" if generic else "no pixel has finite incidence and emission angles"
        else:
            fin = [int(np.isfinite(img.radiance[..., b])[geo_ok].sum()) for b in range(len(names))]
            b = int(np.argmin(fin))
            field = where(b)
            why = f"band {names[b]!r} is NaN or infinite in {int(geo_ok.sum()) - fin[b]} of the {int(geo_ok.sum())} terrain px"
        raise SSMCInputError(f"no valid pixel to classify: {why}", file=img.source, field=field)
    y = img.radiance.reshape(-1, len(names))[img.valid.reshape(-1)]
    sigma0 = np.sqrt(_noise_variance(img, np.zeros((1, len(names))), snr))[0]
    for b in range(len(names)):
        neg = y[:, b] < -NEGATIVE_SIGMAS * sigma0[b]
        if neg.any():
            raise SSMCInputError(
                f"band {names[b]!r}: {neg.mean():.1%} of the {nvalid} valid px have negative radiance beyond the "
                f"noise (down to {float(y[:, b].min()):.6g} {_RAD}; -{NEGATIVE_SIGMAS:g} sigma at L = 0 is "
                f"{-NEGATIVE_SIGMAS * float(sigma0[b]):.3g}): at-sensor radiance T L_ground + L_path cannot be "
                "negative (a negated image or a wrong offset?)", file=img.source, field=where(b))


def _noise_variance(img: Image, m, snr=None):
    """var (..., nb) at model radiance m: the image's noise model, or SNR `snr` at J/pi (shot
    noise), noise-free bands at NOISE_FREE_SNR."""
    from ..sensing import noise as nz
    floor_k = NOISE_FREE_SNR ** 2 / (img.direct / math.pi)
    if snr is not None:
        k = float(snr) ** 2 / (img.direct / math.pi)
        return np.maximum(m, 0.0) / k + 1e-30
    if img.noise is None:
        raise SSMCInputError("the image has no noise model (rendered without [sensor.noise]): give --snr",
                             file=img.source, field="noise")
    v = nz.variance(m, img.noise, floor=0.0)
    ap = np.asarray(img.noise["applied"], bool)
    return np.where(ap, v, np.maximum(m, 0.0) / floor_k) + 1e-30


def _sky_tables(cands, h_function):
    from ..render.bandkernel import sky_table
    from ..render.deferred import SKY_QUADRATURE
    return {c: sky_table(p, h_function, n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE) for c, p in cands.params.items()}


def predict_hapke(img: Image, cands: Candidates, idx, tables=None) -> np.ndarray:
    """Model at-sensor radiance (n, ncand, nb) of every candidate at the pixels `idx` (flat
    indices): core.render.bandkernel.band_radiance at each pixel's own i, e, psi, vis, V_d (module doc)."""
    from ..render.bandkernel import band_radiance
    from ..physics.geometry import angles_to_vectors
    n = idx.size
    i = img.incidence_deg.reshape(-1)[idx]
    e = img.emission_deg.reshape(-1)[idx]
    psi = img.azimuth_deg.reshape(-1)[idx]
    s, v = angles_to_vectors(i, e, psi)                 # normal +Z frame (core.physics.geometry)
    nrm = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    vis = img.sun_visibility.reshape(-1)[idx]
    svf = img.sky_view.reshape(-1)[idx]
    il = types.SimpleNamespace(direct=img.direct, sky=img.sky)
    i, e, psi, vis, svf = (np.asarray(a, np.float64) for a in (i, e, psi, vis, svf))
    nb = len(img.bands)
    out = np.empty((n, len(cands.codes), nb))
    for j, c in enumerate(cands.codes):
        L = band_radiance({c: cands.params[c]}, np.full(n, c, np.int64), nrm, s, v, vis, svf, img.bands, il,
                          h_function=img.h_function, sky_tables=tables)
        out[:, j] = img.transmittance * L + img.path_radiance
    return out


def lambert_albedo(img: Image, cands: Candidates) -> np.ndarray:
    """(ncand, nb) directional-hemispherical reflectance A_c at the flat-ground sun zenith (core.physics.hapke)."""
    from ..physics.hapke import directional_hemispherical_r
    mu0 = math.cos(math.radians(img.sun_zenith_deg))
    return np.stack([np.asarray(directional_hemispherical_r(cands.params[c], np.array(mu0), img.h_function))
                     .reshape(-1) for c in cands.codes])


def predict_lambert(img: Image, albedo, n) -> np.ndarray:
    """Lambertian flat-ground model at-sensor radiance (n, ncand, nb): T A (J mu0 + E_sky) / pi + L_path."""
    mu0 = math.cos(math.radians(img.sun_zenith_deg))
    m = img.transmittance * albedo * (img.direct * mu0 + img.sky) / math.pi + img.path_radiance
    return np.broadcast_to(m, (n,) + m.shape)


def nll(y, m, var):
    """Gaussian negative log-likelihood (n, ncand): 1/2 sum_b [(y - m)^2 / v + ln v] (module doc)."""
    return 0.5 * np.sum((y[:, None, :] - m) ** 2 / var + np.log(var), axis=-1)


def confusable_groups(m, var, codes, d_max=CONFUSABLE_D) -> tuple[list[list[int]], np.ndarray]:
    """(groups, distances): groups (lists of codes, >= 2 members) of candidates whose median
    Mahalanobis distance over the sample pixels (m, var: (n, ncand, nb)) is below d_max
    (transitive closure); distances (ncand, ncand) those medians in noise sigmas."""
    nc = len(codes)
    parent = list(range(nc))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    dist = np.full((nc, nc), np.inf)
    for a in range(nc):
        for b in range(a + 1, nc):
            v = 0.5 * (var[:, a] + var[:, b])
            d = np.sqrt(np.sum((m[:, a] - m[:, b]) ** 2 / v, axis=-1))
            dist[a, b] = dist[b, a] = float(np.median(d)) if d.size else np.inf
            if dist[a, b] < d_max:
                parent[find(a)] = find(b)
    groups: dict = {}
    for a in range(nc):
        groups.setdefault(find(a), []).append(codes[a])
    return [sorted(g) for g in groups.values() if len(g) > 1], dist


def _sample_model(img: Image, cands: Candidates, *, snr=None, method="hapke", tables=None):
    """(sample flat indices, model (n, ncand, nb), variance) at GROUP_SAMPLE pixels at a
    deterministic stride over the valid pixels: what the whole-image decisions (groups, priors)
    are made from."""
    vidx = np.flatnonzero(img.valid.reshape(-1))
    s = _sample_idx(vidx, GROUP_SAMPLE)
    if method == "hapke":
        if tables is None and np.any(img.sky > 0):
            tables = _sky_tables(cands, img.h_function)
        ms = predict_hapke(img, cands, s, tables)
    else:
        ms = predict_lambert(img, lambert_albedo(img, cands), s.size)
    return s, ms, _noise_variance(img, ms, snr)


def decide_groups(img: Image, cands: Candidates, *, snr=None, method="hapke", tables=None):
    """(groups, distances) of `classify` from the whole image's sample (GROUP_SAMPLE pixels at a
    deterministic stride over the valid pixels), for runs that classify the image block by block."""
    _s, ms, var = _sample_model(img, cands, snr=snr, method=method, tables=tables)
    return confusable_groups(ms, var, cands.codes)


#: EM for the priors (`estimate_priors`): iterations at most, and the change of every prior below
#: which it stops
PRIOR_EM_ITER = 5000
PRIOR_EM_TOL = 1e-7


def equal_priors(nc) -> dict:
    """The priors before any estimate: 1 - MIXTURE_PRIOR shared equally by the pure candidates,
    MIXTURE_PRIOR by the candidate pairs' mixtures."""
    npairs = nc * (nc - 1) // 2
    return {"pure": [(1.0 - MIXTURE_PRIOR) / nc] * nc, "pairs": [MIXTURE_PRIOR / max(1, npairs)] * npairs,
            "mixture": MIXTURE_PRIOR, "iterations": 0, "converged": True, "source": "equal"}


#: weight (in pixels) of `equal_priors` in the EM estimate of the priors (`estimate_priors`)
PRIOR_PSEUDO_PIXELS = 1.0


def estimate_priors(q, mix, *, max_iter=PRIOR_EM_ITER, tol=PRIOR_EM_TOL) -> dict:
    """Prior probabilities of the hypotheses "pure candidate c" and "mixture of the pair (i, j)"
    (mixture_log_evidence's pairs) estimated from an image's sample pixels by expectation-
    maximisation (empirical Bayes; module doc, "Mixed pixels"): q (n, nc) pure NLLs, mix the
    (pairs, log evidence) of mixture_log_evidence. E-step: each pixel's posterior over the
    hypotheses; M-step: each hypothesis's prior = (its summed posterior + PRIOR_PSEUDO_PIXELS x its
    equal prior) / (n + PRIOR_PSEUDO_PIXELS): the posterior mean under a Dirichlet prior worth one
    pixel of `equal_priors`, so no class or pair ever gets prior zero and one the image lacks keeps
    ~1/n of its equal share. Each pair's own mixture rate is estimated (pairs that border each
    other in the scene mix, others do not), not derived from the class abundances. Starts from
    `equal_priors`. Returns {"pure": (nc,), "pairs": (npairs,), "mixture": the pairs' sum,
    "iterations": k, "converged": whether the change fell below `tol` within `max_iter`,
    "source": "EM"}."""
    n, nc = q.shape
    pairs, ev = mix
    eq = equal_priors(nc)
    w0 = np.asarray(eq["pure"] + eq["pairs"], np.float64)
    ll = np.concatenate([-q, np.logaddexp(ev[..., 0], ev[..., 1])], axis=1)          # (n, H) log evidence
    L = np.exp(ll - ll.max(axis=1, keepdims=True))
    w = w0.copy()
    it, done = 0, False
    for it in range(1, max_iter + 1):
        R = w * (L.T @ (1.0 / (L @ w)))                    # summed posterior of each hypothesis
        new = (R + PRIOR_PSEUDO_PIXELS * w0) / (n + PRIOR_PSEUDO_PIXELS)
        done = np.max(np.abs(new - w)) < tol
        w = new
        if done:
            break
    return {"pure": w[:nc].tolist(), "pairs": w[nc:].tolist(), "mixture": float(w[nc:].sum()), "iterations": it,
            "converged": bool(done), "source": "EM"}


def decide_priors(img: Image, cands: Candidates, *, snr=None, method="hapke", tables=None) -> dict:
    """`estimate_priors` over the whole image's sample (as `decide_groups`), for `classify`'s
    `priors` (a tiled run decides them once on the driver)."""
    s, ms, var = _sample_model(img, cands, snr=snr, method=method, tables=tables)
    y = img.radiance.reshape(-1, len(img.bands))[s].astype(np.float64)
    if not s.size:
        return equal_priors(len(cands.codes))
    return estimate_priors(nll(y, ms, var), mixture_log_evidence(img, y, ms, snr))


@dataclass
class Result:
    """One classifier's output over the image: label (ny, nx) int64 (code, group label or NODATA),
    confidence (posterior probability that the label is the pixel's majority class, equal priors
    over the pure candidates, MIXTURE_PRIOR on two-class mixtures), margin (NLL of the best pure
    candidate outside the label minus that of the best one inside it), best code (the label's
    most likely pure member), the groups, the pairwise median distances (noise sigmas), mixed
    (posterior probability that the pixel is a two-class mixture; None where not modelled) and the
    priors used (`estimate_priors`)."""
    method: str
    label: np.ndarray
    confidence: np.ndarray
    margin: np.ndarray
    best_code: np.ndarray
    groups: list
    distances: np.ndarray
    codes: list
    mixed: np.ndarray | None = None
    priors: dict | None = None

    def label_of(self, code: int) -> int:
        for k, g in enumerate(self.groups):
            if code in g:
                return GROUP_LABEL_BASE + k
        return int(code)


def _sample_idx(valid_idx, n):
    if valid_idx.size <= n:
        return valid_idx
    return valid_idx[np.linspace(0, valid_idx.size - 1, n).round().astype(np.int64)]


def _log_ndtr_diff(b, a):
    """ln(Phi(b) - Phi(a)) for b >= a, stable in both tails (Phi the standard normal CDF)."""
    from scipy.special import log_ndtr
    up = a > 0                                     # both in the upper tail: Phi(b) - Phi(a) = Phi(-a) - Phi(-b)
    hi = np.where(up, -a, b)
    lo = np.where(up, -b, a)
    lh, ll = log_ndtr(hi), log_ndtr(lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        return lh + np.log1p(-np.exp(np.minimum(ll - lh, 0.0)))


def mixture_log_evidence(img: Image, y, m, snr=None):
    """Two-class linear mixtures (module doc, "Mixed pixels"): for every candidate pair (i < j) the
    log of the likelihood integrated over the area fraction a of i (m(a) = a m_i + (1 - a) m_j,
    uniform prior on a in [0, 1]), split at a = 1/2 into the part where i is the majority
    (a in [1/2, 1]) and where j is. Laplace (Gaussian in a) with the noise variance fixed at the
    mixture radiance of the weighted least-squares fraction (clipped to [0, 1]); the Gaussian
    integral truncated to each half exactly (normal CDF). y (n, nb), m (n, nc, nb). Returns
    (pairs (npairs, 2) int candidate indices, log evidence (n, npairs, 2): [..., 0] majority i,
    [..., 1] majority j)."""
    n, nc, nb = m.shape
    pairs, out = [], []
    vy = _noise_variance(img, np.maximum(y, 0.0), snr)[:, None, :]                 # (n, 1, nb)
    half_ln_2pi = 0.5 * math.log(2.0 * math.pi)
    for i in range(nc - 1):
        J = np.arange(i + 1, nc)
        mj = m[:, i + 1:, :]
        d = m[:, i:i + 1, :] - mj                                                 # (n, k, nb)
        r = y[:, None, :] - mj
        with np.errstate(divide="ignore", invalid="ignore"):
            a1 = np.clip(np.sum(r * d / vy, -1) / np.sum(d * d / vy, -1), 0.0, 1.0)
        a1 = np.nan_to_num(a1, nan=0.5)
        vv = _noise_variance(img, mj + a1[..., None] * d, snr)
        S = np.sum(d * d / vv, -1)                                                # 1 / sigma_a^2
        flat = S < 1e-12                                                          # identical signatures
        Ss = np.where(flat, 1.0, S)
        au = np.where(flat, 0.5, np.sum(r * d / vv, -1) / Ss)
        q_u = 0.5 * np.sum((r - au[..., None] * d) ** 2 / vv + np.log(vv), -1)
        s = 1.0 / np.sqrt(Ss)
        base = -q_u + np.log(s) + half_ln_2pi
        lo_half = base + _log_ndtr_diff((0.5 - au) / s, (0.0 - au) / s)           # a in [0, 1/2]: j majority
        hi_half = base + _log_ndtr_diff((1.0 - au) / s, (0.5 - au) / s)           # a in [1/2, 1]: i majority
        lo_half = np.where(flat, -q_u + math.log(0.5), lo_half)
        hi_half = np.where(flat, -q_u + math.log(0.5), hi_half)
        out.append(np.stack([hi_half, lo_half], -1))
        pairs.extend((i, int(j)) for j in J)
    if not pairs:
        return np.zeros((0, 2), np.int64), np.zeros((n, 0, 2))
    return np.asarray(pairs, np.int64), np.concatenate(out, axis=1)


def _label_posterior(q, lab_of, mix=None, priors=None):
    """(distinct labels, label index per candidate, posterior (n, nL) of each label, P(mixed) (n,))
    from the pure NLLs q (n, nc) and the mixture evidence `mix` ((pairs, log evidence) of
    mixture_log_evidence, or None: pure candidates only, equal priors) under `priors`
    (`estimate_priors` / `equal_priors`): a mixture's mass goes to the label of its majority class."""
    n, nc = q.shape
    labels, inv = np.unique(lab_of, return_inverse=True)
    if mix is None:
        lw_pure = -q - math.log(nc)
    else:
        priors = priors or equal_priors(nc)
        lw_pure = -q + np.log(np.asarray(priors["pure"], np.float64))
    parts = [lw_pure]
    if mix is not None and mix[0].size:
        pairs, ev = mix
        lw_mix = ev + np.log(np.asarray(priors["pairs"], np.float64))[None, :, None]  # (n, npairs, 2)
        parts.append(lw_mix.reshape(n, -1))
    ref = np.max(np.concatenate([p.max(axis=1, keepdims=True) for p in parts], axis=1), axis=1, keepdims=True)
    mass = np.zeros((n, labels.size))
    wp = np.exp(lw_pure - ref)
    for c in range(nc):
        mass[:, inv[c]] += wp[:, c]
    pmix = np.zeros(n)
    if len(parts) > 1:
        wm = np.exp(lw_mix - ref[..., None])
        for k in range(pairs.shape[0]):
            mass[:, inv[pairs[k, 0]]] += wm[:, k, 0]
            mass[:, inv[pairs[k, 1]]] += wm[:, k, 1]
        pmix = wm.sum(axis=(1, 2))
    tot = mass.sum(axis=1, keepdims=True)
    return labels, inv, mass / tot, pmix / tot[:, 0]


def classify(img: Image, cands: Candidates, *, snr=None, method="hapke", progress=None,
             chunk_elements=CHUNK_ELEMENTS, groups=None, tables=None, albedo=None, mixtures=True,
             priors=None) -> Result:
    """Classify every valid pixel of `img` with method "hapke" (the forward model at each pixel's
    geometry) or "lambert" (flat-ground Lambertian baseline); module doc. snr: override the
    image's noise model with shot noise of this SNR at J/pi. progress(fraction, message).
    groups: (groups, distances) decided elsewhere (`decide_groups` over the whole image: a block of
    a tiled run, core.scale.scaleclassify) instead of from `img`'s own sample; tables: the sky tables
    (`_sky_tables`), albedo: `lambert_albedo` already computed. mixtures: two-class mixtures
    compete with the pure candidates under priors estimated from the image (module doc, "Mixed
    pixels"; False: pure candidates only, equal priors: the classifier before issue #25); priors:
    `decide_priors` made elsewhere (a tiled run) instead of from `img`'s own sample. Per pixel the result depends only on that pixel's data, the
    candidates and the groups."""
    if method not in ("hapke", "lambert"):
        raise SSMCInputError(f"unknown method {method!r}", field="method")
    ny, nx = img.shape
    nc, nb = len(cands.codes), len(img.bands)
    y_all = img.radiance.reshape(-1, nb)
    vidx = np.flatnonzero(img.valid.reshape(-1))
    if tables is None:
        tables = _sky_tables(cands, img.h_function) if (method == "hapke" and np.any(img.sky > 0)) else None
    if albedo is None and method == "lambert":
        albedo = lambert_albedo(img, cands)

    def model(idx):
        if method == "hapke":
            return predict_hapke(img, cands, idx, tables)
        return predict_lambert(img, albedo, idx.size)

    groups, dist = groups if groups is not None else decide_groups(img, cands, snr=snr, method=method, tables=tables)
    if mixtures and priors is None:
        priors = decide_priors(img, cands, snr=snr, method=method, tables=tables)
    lab_of = np.array([next((GROUP_LABEL_BASE + k for k, g in enumerate(groups) if c in g), c)
                       for c in cands.codes], np.int64)
    label = np.full(ny * nx, NODATA, np.int64)
    best = np.full(ny * nx, NODATA, np.int64)
    conf = np.full(ny * nx, np.nan, np.float32)
    margin = np.full(ny * nx, np.nan, np.float32)
    mixed = np.full(ny * nx, np.nan, np.float32) if mixtures else None
    # per pixel: nc x nb model values and (with mixtures) ~nc (nc - 1) mixture evidences
    per_px = nc * nb + (nc * (nc - 1) if mixtures else 0)
    step = max(1, int(chunk_elements // max(1, per_px)))
    codes_arr = np.asarray(cands.codes, np.int64)
    for k0 in range(0, vidx.size, step):
        idx = vidx[k0:k0 + step]
        y = y_all[idx].astype(np.float64)
        m = model(idx)
        q = nll(y, m, _noise_variance(img, m, snr))                                  # (n, nc)
        mix = mixture_log_evidence(img, y, m, snr) if mixtures else None
        labels, inv, post, pmix = _label_posterior(q, lab_of, mix, priors)
        u = np.argmax(post, axis=1)
        rows = np.arange(idx.size)
        lab = labels[u]
        same = inv[None, :] == u[:, None]                                             # (n, nc)
        j = np.argmin(np.where(same, q, np.inf), axis=1)                             # label's best member
        conf[idx] = post[rows, u].astype(np.float32)
        other = np.where(same, np.inf, q).min(axis=1) - q[rows, j]
        margin[idx] = np.where(np.isfinite(other), other, np.nan).astype(np.float32)
        label[idx] = lab
        best[idx] = codes_arr[j]
        if mixtures:
            mixed[idx] = pmix.astype(np.float32)
        if progress is not None:
            progress(min(1.0, (k0 + idx.size) / max(1, vidx.size)),
                     f"classify ({method}): {k0 + idx.size:,}/{vidx.size:,} px")
    return Result(method=method, label=label.reshape(ny, nx), confidence=conf.reshape(ny, nx),
                  margin=margin.reshape(ny, nx), best_code=best.reshape(ny, nx), groups=groups,
                  distances=dist, codes=list(cands.codes),
                  mixed=None if mixed is None else mixed.reshape(ny, nx), priors=priors)


def sam_reference(img: Image, cands: Candidates, tables=None) -> np.ndarray:
    """(ncand, nb) reference spectra of the spectral angle mapper: each candidate's ground-leaving
    radiance (W m^-2 sr^-1 um^-1, without T and L_path) on flat ground under the image's sun
    (incidence = the flat-ground sun zenith), viewed at nadir, in full sun and open sky
    (core.render.bandkernel.band_radiance, as `predict_hapke`)."""
    import dataclasses
    one = np.ones((1, 1))
    ref_img = dataclasses.replace(
        img, radiance=np.zeros((1, 1, len(img.bands))), incidence_deg=one * img.sun_zenith_deg,
        emission_deg=0 * one, azimuth_deg=0 * one, sun_visibility=one, sky_view=one,
        valid=np.ones((1, 1), bool), normal_z=None, position=None, truth=None)
    if tables is None and np.any(img.sky > 0):
        tables = _sky_tables(cands, img.h_function)
    m = predict_hapke(ref_img, cands, np.array([0]), tables)[0]
    return (m - img.path_radiance) / img.transmittance


def classify_sam(img: Image, cands: Candidates, *, reference=None, tables=None,
                 chunk_elements=CHUNK_ELEMENTS) -> Result:
    """Spectral angle mapper (SAM; Kruse et al. 1993), the standard remote-sensing spectral
    classifier, as a second baseline: the angle between the pixel's path-corrected spectrum
    (y - L_path) / T and each candidate's `sam_reference` spectrum (flat ground, nadir view, the
    image's sun); the smallest angle wins. Brightness (slope, shadow) scales the spectrum and does
    not change the angle; the spectral shape's change with the geometry does. No noise model and no
    probability: confidence NaN, margin = second-smallest minus smallest angle (deg), no groups;
    distances = the pairwise angles between the reference spectra (deg). A pixel whose spectrum has
    no positive length gets NODATA."""
    ny, nx = img.shape
    nc, nb = len(cands.codes), len(img.bands)
    ref = sam_reference(img, cands, tables) if reference is None else np.asarray(reference, np.float64)
    rn = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    y_all = img.radiance.reshape(-1, nb)
    vidx = np.flatnonzero(img.valid.reshape(-1))
    label = np.full(ny * nx, NODATA, np.int64)
    margin = np.full(ny * nx, np.nan, np.float32)
    codes_arr = np.asarray(cands.codes, np.int64)
    step = max(1, int(chunk_elements // max(1, nc * nb)))
    for k0 in range(0, vidx.size, step):
        idx = vidx[k0:k0 + step]
        x = (y_all[idx].astype(np.float64) - img.path_radiance) / img.transmittance
        xn = np.linalg.norm(x, axis=1)
        ok = xn > 0
        cosang = np.clip((x / np.where(ok, xn, 1.0)[:, None]) @ rn.T, -1.0, 1.0)
        ang = np.degrees(np.arccos(cosang))                                            # (n, nc)
        order = np.argsort(ang, axis=1, kind="stable")
        rows = np.arange(idx.size)
        label[idx] = np.where(ok, codes_arr[order[:, 0]], NODATA)
        gap = ang[rows, order[:, 1]] - ang[rows, order[:, 0]] if nc > 1 else np.full(idx.size, np.nan)
        margin[idx] = np.where(ok, gap, np.nan).astype(np.float32)
    return Result(method="sam", label=label.reshape(ny, nx), confidence=np.full((ny, nx), np.nan, np.float32),
                  margin=margin.reshape(ny, nx), best_code=label.reshape(ny, nx).copy(), groups=[],
                  distances=sam_angles(ref), codes=list(cands.codes))


def sam_angles(reference) -> np.ndarray:
    """(ncand, ncand) angles (deg) between the SAM reference spectra."""
    ref = np.asarray(reference, np.float64)
    rn = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(rn @ rn.T, -1.0, 1.0)))


# --- accuracy ------------------------------------------------------------------------------------------

def confusion(truth_labels, labels, mask=None) -> dict:
    """Confusion matrix (rows truth, columns predicted) over the labels present, overall accuracy and
    Cohen's kappa = (p_o - p_e) / (1 - p_e). Pixels where either is NODATA (or mask False) are left
    out."""
    t = np.asarray(truth_labels).reshape(-1)
    p = np.asarray(labels).reshape(-1)
    ok = (t != NODATA) & (p != NODATA)
    if mask is not None:
        ok &= np.asarray(mask).reshape(-1)
    t, p = t[ok], p[ok]
    labs = sorted(set(np.unique(t).tolist()) | set(np.unique(p).tolist()))
    pos = {v: k for k, v in enumerate(labs)}
    mat = np.zeros((len(labs), len(labs)), np.int64)
    if t.size:
        np.add.at(mat, (np.array([pos[v] for v in t.tolist()]), np.array([pos[v] for v in p.tolist()])), 1)
    n = int(mat.sum())
    po = float(np.trace(mat)) / n if n else float("nan")
    pe = float(np.sum(mat.sum(0) * mat.sum(1))) / n ** 2 if n else float("nan")
    kappa = (po - pe) / (1.0 - pe) if n and pe < 1.0 else (1.0 if n and po == 1.0 else float("nan"))
    return {"labels": labs, "matrix": mat.tolist(), "pixels": n, "overall_accuracy": po, "kappa": kappa}


def truth_labels(result: Result, truth) -> np.ndarray:
    """Truth codes mapped to the result's labels (a code in a confusable group -> the group label;
    a code that is no candidate stays itself and so counts as an error)."""
    t = np.asarray(truth, np.int64)
    out = t.copy()
    for k, g in enumerate(result.groups):
        out[np.isin(t, g)] = GROUP_LABEL_BASE + k
    return out


def slope_deg(img: Image):
    """Terrain slope per pixel (deg from vertical, from the normal's Z), or None without normals."""
    if img.normal_z is None:
        return None
    return np.degrees(np.arccos(np.clip(np.nan_to_num(np.asarray(img.normal_z, np.float64), nan=1.0), -1.0, 1.0)))


def subsets(img: Image) -> dict:
    """Pixel masks of the accuracy report: all, flat_nadir, sloped_or_oblique (FLAT_DEG, NADIR_DEG)
    and one per terrain slope class of SLOPE_CLASSES_DEG ("slope_0_5_deg", ..., [lo, hi) deg; the
    last includes 90), whatever the view."""
    v = img.valid
    tilt = slope_deg(img)
    if tilt is None:
        return {"all": v}
    flat = v & (tilt < FLAT_DEG) & (np.nan_to_num(img.emission_deg, nan=90.0) < NADIR_DEG)
    out = {"all": v, "flat_nadir": flat, "sloped_or_oblique": v & ~flat}
    for name, lo, hi, top in slope_classes():
        out[name] = v & (tilt >= lo) & ((tilt <= hi) if top else (tilt < hi))
    return out


def slope_classes() -> list:
    """[(subset name, lo, hi, last)] of SLOPE_CLASSES_DEG: "slope_0_5_deg", ... ([lo, hi) deg, the
    last closed)."""
    e = SLOPE_CLASSES_DEG
    return [(f"slope_{lo:g}_{hi:g}_deg", lo, hi, k == len(e) - 2) for k, (lo, hi) in enumerate(zip(e[:-1], e[1:]))]


def accuracy_report(img: Image, result: Result, truth) -> dict:
    """{subset: confusion(...)} for the subsets of `subsets(img)`, each with, beside the
    group-lenient overall_accuracy (a truth code in a confusable group counts as right when the
    pixel gets the group's label), strict_accuracy (the label must be the truth code itself: a group
    label is never right) and best_code_accuracy (the most likely pure code, a guess inside a group,
    equals the truth code), over the same pixels."""
    tl = truth_labels(result, truth)
    t = np.asarray(truth, np.int64)
    out = {}
    for name, mask in subsets(img).items():
        c = confusion(tl, result.label, mask)
        ok = mask & (tl != NODATA) & (result.label != NODATA)
        n = int(ok.sum())
        c["strict_accuracy"] = float(np.sum(result.label[ok] == t[ok])) / n if n else float("nan")
        c["best_code_accuracy"] = float(np.sum(result.best_code[ok] == t[ok])) / n if n else float("nan")
        out[name] = c
    return out


def reliability(result: Result, truth, mask=None, bins=RELIABILITY_BINS) -> list:
    """Calibration of the confidence against a truth: per confidence bin ([lo, hi), the last closed)
    the pixels, their mean confidence, the fraction whose label is right (group-lenient, as
    overall_accuracy), the gap (accuracy - mean confidence), the expected number of wrong labels if
    the confidence were calibrated (sum of 1 - confidence) and the number observed."""
    tl = truth_labels(result, truth).reshape(-1)
    lab = result.label.reshape(-1)
    cf = np.asarray(result.confidence, np.float64).reshape(-1)
    ok = (tl != NODATA) & (lab != NODATA) & np.isfinite(cf)
    if mask is not None:
        ok &= np.asarray(mask).reshape(-1)
    rows = []
    for k, (lo, hi) in enumerate(zip(bins[:-1], bins[1:])):
        top = k == len(bins) - 2
        sel = ok & (cf >= lo) & ((cf <= hi) if top else (cf < hi))
        n = int(sel.sum())
        right = lab[sel] == tl[sel]
        rows.append({"confidence": [lo, hi], "pixels": n,
                     "mean_confidence": float(cf[sel].mean()) if n else None,
                     "accuracy": float(right.mean()) if n else None,
                     "gap": float(right.mean() - cf[sel].mean()) if n else None,
                     "expected_wrong": float(np.sum(1.0 - cf[sel])), "wrong": int(n - right.sum())})
    return rows


# --- map space ---------------------------------------------------------------------------------------

def to_map(values, position, valid, grid_shape, x0, y0, dx, dy, *, priority=None, fill=NODATA):
    """Image pixels onto a regular map grid (row 0 north; x0, y0 the centre of cell (0, 0), m; dx,
    dy > 0): each cell takes the pixel whose world position falls in it (the one with the highest
    `priority` where several do); cells no pixel falls in get `fill`. Returns (grid array, hit mask)."""
    ny, nx = grid_shape
    v = np.asarray(values).reshape(-1)
    p = np.asarray(position).reshape(-1, 2)
    ok = np.asarray(valid).reshape(-1) & np.all(np.isfinite(p), axis=-1)
    col = np.rint((p[:, 0] - x0) / dx)
    row = np.rint((y0 - p[:, 1]) / dy)
    ok &= (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
    cell = (row[ok] * nx + col[ok]).astype(np.int64)
    vals = v[ok]
    pr = np.zeros(vals.size) if priority is None else np.nan_to_num(np.asarray(priority).reshape(-1)[ok], nan=-1)
    order = np.lexsort((pr, cell))               # by cell, then priority ascending: the last wins
    cs = cell[order]
    last = np.ones(cs.size, bool)
    last[:-1] = cs[1:] != cs[:-1]
    out = np.full(ny * nx, fill, dtype=np.asarray(values).dtype)
    out[cs[last]] = vals[order][last]
    hit = np.zeros(ny * nx, bool)
    hit[cell] = True
    return out.reshape(ny, nx), hit.reshape(ny, nx)


# --- per-pixel w retrieval (optional) ---------------------------------------------------------------

#: the retrieval's grid, uniform in gamma = sqrt(1 - w) (the radiance is close to linear in gamma:
#: H(mu, w) = 1 / (1 + 2 mu gamma) to first order, notes §2), w from 0 to 0.999 (the fit range of
#: core.physics.paramspec); the interpolation is linear in gamma
GAMMA_GRID = np.linspace(1.0, math.sqrt(1.0 - 0.999), 24)
W_GRID = 1.0 - GAMMA_GRID ** 2
#: sky-factor quadrature of the grid materials (n x n; the deferred render uses 32): the sky term is
#: a fraction of the radiance and the grid only brackets w
RETRIEVAL_SKY_QUADRATURE = 16


def retrieve_w(img: Image, cands: Candidates, result: Result, *, snr=None, progress=None,
               chunk_elements=CHUNK_ELEMENTS):
    """Per-pixel single-scattering albedo w per band for the pixel's best code (`result.best_code`;
    its other parameters the library entry's): band b's model radiance depends on w_b alone, so it
    is evaluated on W_GRID (core.render.bandkernel.band_radiance at the pixel's geometry, as `classify`)
    and inverted by interpolation linear in gamma = sqrt(1 - w) where it increases with w; the 1-sigma uncertainty is
    sqrt(v_b(y)) / |dm_b/dw| (the noise model's variance through the local slope). Returns (w,
    sigma), (ny, nx, nb) float32, NaN where the radiance is outside the grid's range or the model
    is not monotonic in w there."""
    from ..render.bandkernel import sky_table
    ny, nx = img.shape
    nb = len(img.bands)
    G = W_GRID.size
    w_out = np.full((ny * nx, nb), np.nan, np.float32)
    s_out = np.full((ny * nx, nb), np.nan, np.float32)
    best = result.best_code.reshape(-1)
    y_all = img.radiance.reshape(-1, nb)
    step = max(1, int(chunk_elements // (G * nb)))
    done, total = 0, int(np.sum(best != NODATA))
    for c in cands.codes:
        idx_all = np.flatnonzero(best == c)
        if not idx_all.size:
            continue
        p = cands.params[c]
        grid = Candidates(codes=list(range(G)), params={k: p.replace(w=np.full(nb, float(W_GRID[k]))) for k in range(G)})
        tables = None
        if np.any(img.sky > 0):
            tables = {k: sky_table(q, img.h_function, n_mu=RETRIEVAL_SKY_QUADRATURE, n_psi=RETRIEVAL_SKY_QUADRATURE)
                      for k, q in grid.params.items()}
        for k0 in range(0, idx_all.size, step):
            idx = idx_all[k0:k0 + step]
            m = predict_hapke(img, grid, idx, tables)                     # (n, G, nb)
            y = y_all[idx].astype(np.float64)
            mono = np.all(np.diff(m, axis=1) > 0, axis=1)                 # (n, nb)
            j = np.sum(m <= y[:, None, :], axis=1) - 1                    # grid points below y
            jc = np.clip(j, 0, G - 2)
            m0 = np.take_along_axis(m, jc[:, None, :], axis=1)[:, 0]
            m1 = np.take_along_axis(m, jc[:, None, :] + 1, axis=1)[:, 0]
            g0, g1 = GAMMA_GRID[jc], GAMMA_GRID[jc + 1]
            ok = mono & (y >= m[:, 0]) & (y <= m[:, -1])                  # inside the grid's range
            with np.errstate(invalid="ignore", divide="ignore"):
                g_hat = g0 + (y - m0) * (g1 - g0) / (m1 - m0)             # linear in gamma
                w_hat = 1.0 - g_hat ** 2
                slope = np.abs((m1 - m0) / (g1 - g0)) / (2.0 * np.maximum(g_hat, 1e-6))   # |dm/dw|
                sig = np.sqrt(_noise_variance(img, np.maximum(y, 0.0), snr)) / slope
            w_out[idx] = np.where(ok, w_hat, np.nan)
            s_out[idx] = np.where(ok, sig, np.nan)
            done += idx.size
            if progress is not None:
                progress(done / max(1, total), f"w retrieval: {done:,}/{total:,} px")
    return w_out.reshape(ny, nx, nb), s_out.reshape(ny, nx, nb)

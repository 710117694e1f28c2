"""Sensor noise and spatial model for the render outputs (issue #16 item 1; optional, off by default).

What a real sensor adds to the at-sensor radiance L (W m^-2 sr^-1 um^-1, band-averaged), applied in
this order, per band, to the bands the scene's `[sensor.noise] bands` names (default all):

1. Optics: a Gaussian point-spread function given by the MTF at Nyquist (0.5 cycle/px):
   MTF(f) = exp(-2 pi^2 sigma^2 f^2)  =>  sigma_px = sqrt(-2 ln MTF_N) / pi   (applied to L as
   that transfer function in the Fourier domain, `blur`).
2. Photon shot noise: the signal in electrons is N = k L with k (e- per W m^-2 sr^-1 um^-1)
   - model "snr":    k = SNR^2 / L_ref (shot-noise-limited SNR at the reference radiance L_ref;
                     L_ref default J / pi, a white Lambertian facing the sun, per band);
   - model "photon": k = (pi D^2 / 4) IFOV^2 dlambda t QE lambda / (h c)  (aperture diameter D m,
                     IFOV rad, band FWHM dlambda um, integration time t s, quantum efficiency QE,
                     band centre lambda m; radiance x etendue x bandwidth x time = energy, / h c
                     / lambda = photons);
   electrons ~ Poisson(k L): below 10 electrons by inverting the CDF, up to POISSON_NORMAL_MIN = 1000
   by PTRS (exact), from 1000 as the Cornish-Fisher quantile (a skewness- and kurtosis-corrected
   normal quantile, rounded to a count: within total variation POISSON_CF_MISMATCH = 5e-5 of the
   Poisson, one electron off where it differs; noise version 2, issue #30).
3. Read noise: + Normal(0, read_noise_e) electrons; back to radiance L' = electrons / k.
4. Quantisation (optional): L' through the DN step of `[sensor.dn]` (paper Eq. 4.1-2: DN, then
   back to the radiance at that DN's level), variance step^2 / 12.

The variance the classifier uses (core.classification.classify), in (W m^-2 sr^-1 um^-1)^2:
    var(L) = L / k + (read_noise_e / k)^2 + step(L)^2 / 12.
Seeded and counter-based (`pixel_words`: numpy's Philox-4x64 keyed by (seed, band, global row),
counter = block 2^64 + global column): a pixel's noise depends on where it is in the whole image, not on the
window it is computed in, and the PSF is a finite separable kernel (`psf_kernel`, radius
`psf_radius_px`), so a tile with that halo equals the untiled image bit for bit (core.scale.scaleout).
(Before issue #30 the draws were one PCG64 stream over the image and the PSF an FFT filter: the
noisy pixels of a given seed differ from those of earlier versions; the distribution is the same.
Noise version 2, render.json "noise" "version": the Cornish-Fisher count from 1000 electrons, the
words by block, the PSF in float32: again other pixels for a seed, 1.7-2.2x less CPU time;
docs/scaleout.md "Fourth round".) The whole model, its
per-band coefficients and the seed go into render.json under "noise" (`describe`), so an image
carries its own noise model.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from ...errors import SSMCInputError

H_PLANCK = 6.62607015e-34      # J s
C_LIGHT = 2.99792458e8         # m s^-1
MODELS = ("snr", "photon")

# What makes a noise model's outputs finite and meaningful (checked by `check_model` before any
# rendering; the outputs are float32 radiance):
F32_MAX = float(np.finfo(np.float32).max)    # largest float32 radiance, W m^-2 sr^-1 um^-1
F32_EPS = float(np.finfo(np.float32).eps)    # float32 relative step, 2^-23
#: electrons at the reference brightness above which the relative shot noise 1/sqrt(N) is below half
#: a float32 step (eps/2): the noise is no longer representable in the output, (2 / eps)^2 ~ 2.8e14
#: (SNR <= 2 / eps ~ 1.7e7); also 3.3e4 times below numpy's Poisson limit (~9.2e18)
MAX_ELECTRONS = (2.0 / F32_EPS) ** 2
#: standard deviations (and electrons) of headroom that must stay finite in float32 (a Gaussian
#: beyond 10 sigma: probability 1.5e-23 per pixel)
TAIL = 10.0

#: the [sensor.noise] keys' defaults (core.render.scene.SCHEMA holds the same keys with docs and bounds)
DEFAULTS = {"enabled": False, "seed": 0, "bands": None, "model": "snr", "snr": 100.0,
            "reference_radiance_w_m2_sr_um": None, "aperture_diameter_m": None, "ifov_urad": None,
            "integration_time_s": None, "quantum_efficiency": 0.8, "read_noise_e": 0.0,
            "quantise": False, "mtf_nyquist": None}


def _per_band(v, nb, name, *, file=None):
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.full(nb, float(a[0]))
    if a.size != nb:
        raise SSMCInputError(f"has {a.size} values but the sensor has {nb} bands", file=file,
                             entry="[sensor.noise]", field=name)
    return a


def psf_sigma_px(mtf_nyquist) -> float:
    """Gaussian PSF standard deviation (px) whose MTF at Nyquist (0.5 cycle/px) is `mtf_nyquist`:
    MTF(f) = exp(-2 pi^2 sigma^2 f^2) -> sigma = sqrt(-2 ln MTF_N) / pi."""
    m = float(mtf_nyquist)
    if not 0.0 < m <= 1.0:
        raise SSMCInputError(f"MTF at Nyquist {m} must be in (0, 1]", entry="[sensor.noise]", field="mtf_nyquist")
    return math.sqrt(-2.0 * math.log(m)) / math.pi


#: radius (px) of the PSF's kernel at least (psf_radius_px): its response (`psf_response`) is exact
#: at 0 and at Nyquist and within 1e-2 of the transfer function between (measured 8.6e-3 at MTF_N
#: 0.3, 7.3e-3 at 0.6, 3.6e-3 at 0.05; tests/core/test_tiles30_noise.py)
PSF_MIN_RADIUS_PX = 16
#: quadrature points over 0..0.5 cycle/px for the kernel's taps
_PSF_QUAD = 2048


def psf_radius_px(sigma_px: float) -> int:
    """Radius (px) of the PSF kernel of `blur`: the halo of pixels a tile needs around its own for
    the PSF to equal the untiled one (core.scale.scaleout): max(PSF_MIN_RADIUS_PX, ceil(6 sigma))."""
    return max(PSF_MIN_RADIUS_PX, int(math.ceil(6.0 * float(sigma_px))))


@functools.lru_cache(maxsize=64)
def psf_kernel(sigma_px: float) -> tuple:
    """The PSF's 1-D kernel taps k[-R..R] (R = psf_radius_px; the 2-D PSF is k x k, separable like
    its transfer function exp(-2 pi^2 sigma^2 (fx^2 + fy^2))): the band-limited Gaussian
    k[n] = 2 int_0^0.5 H(f) cos(2 pi f n) df (the inverse of the sampled transfer function, not the
    sampled Gaussian, which aliases for sigma < 1 px), truncated at R and corrected by the
    smallest change that makes its response exactly 1 at f = 0 (a constant stays constant) and
    exactly MTF_N at Nyquist (the stated MTF). Computed with Python's math (the same taps on every
    machine of a cluster)."""
    s = float(sigma_px)
    R = psf_radius_px(s)
    m = _PSF_QUAD
    fs = [0.5 * (j + 0.5) / m for j in range(m)]                 # midpoint rule over 0..0.5
    Hs = [math.exp(-2.0 * math.pi ** 2 * s * s * f * f) for f in fs]
    k = [2.0 * sum(h * math.cos(2.0 * math.pi * f * n) for f, h in zip(fs, Hs)) * (0.5 / m)
         for n in range(R + 1)]
    hn = math.exp(-2.0 * math.pi ** 2 * s * s * 0.25)
    # response A(f) = k0 + 2 sum k_n cos(2 pi f n): constraints A(0) = 1, A(0.5) = hn; minimum-norm
    # correction d_n = a + b (-1)^n (weights 1 for n = 0, 2 otherwise, as the taps enter A)
    w = [1.0] + [2.0] * R
    sg = [(-1.0) ** n for n in range(R + 1)]
    e0 = 1.0 - sum(wi * ki for wi, ki in zip(w, k))
    e1 = hn - sum(wi * si * ki for wi, si, ki in zip(w, sg, k))
    s00 = sum(wi * wi for wi in w)
    s01 = sum(wi * wi * si for wi, si in zip(w, sg))
    det = s00 * s00 - s01 * s01
    a = (e0 * s00 - e1 * s01) / det
    b = (e1 * s00 - e0 * s01) / det
    k = [ki + wi * (a + b * si) for ki, wi, si in zip(k, w, sg)]
    return tuple(k[:0:-1] + k)


def psf_response(sigma_px: float, f) -> np.ndarray:
    """The kernel's response at frequencies f (cycle/px): k0 + 2 sum k_n cos(2 pi f n)."""
    k = np.asarray(psf_kernel(sigma_px))
    R = (k.size - 1) // 2
    n = np.arange(-R, R + 1)
    return np.cos(2.0 * np.pi * np.asarray(f, dtype=np.float64)[..., None] * n) @ k


def blur(x, sigma_px: float, dtype=np.float64) -> np.ndarray:
    """x (ny, nx) through the Gaussian PSF of `psf_sigma_px`: the separable kernel `psf_kernel`
    (radius psf_radius_px), rows then columns, the image's edge values repeated beyond its border,
    in `dtype` (scipy.ndimage sums each output in float64; float32 rounds the rows' result and the
    output to float32, relative 2^-24 each: `apply` uses it, its output being float32 radiance).
    Each output pixel is the same arithmetic on its (2R+1)^2 neighbours wherever the image is cut:
    a window with R px of halo around a part of the image gives that part's pixels bit for bit."""
    from scipy.ndimage import correlate1d
    x = np.asarray(x, dtype=dtype)
    k = np.asarray(psf_kernel(float(sigma_px)), dtype=np.float64)
    y = correlate1d(x, k, axis=1, mode="nearest")
    return correlate1d(y, k, axis=0, mode="nearest")


def model_for(cfg: dict, bands, direct, *, dn=None, file=None) -> dict:
    """The resolved noise model (JSON-able, recorded in render.json) for the [sensor.noise] table
    `cfg` (defaults: DEFAULTS), core.physics.spectral.BandSet `bands`, direct irradiance J per band
    (W m^-2 um^-1, for the default reference radiance J/pi) and the [sensor.dn] table `dn`
    (quantisation). Per band: electrons_per_radiance k, read_noise_e, step (radiance per DN at
    gamma 1; None when not quantised), applied (bool)."""
    c = {**DEFAULTS, **(cfg or {})}
    if not c["enabled"]:          # off (the default): nothing to resolve, the radiance is left as it is
        return {"enabled": False, "note": "[sensor.noise] off: the radiance is noise-free"}
    nb = len(bands)
    names = list(bands.names)
    if c["model"] not in MODELS:
        raise SSMCInputError(f"unknown value {c['model']!r}; expected one of {', '.join(MODELS)}", file=file,
                             entry="[sensor.noise]", field="model")
    sel = c["bands"]
    if sel is None:
        applied = [True] * nb
    else:
        unknown = [b for b in sel if b not in names]
        if unknown:
            raise SSMCInputError(f"unknown band(s) {unknown}; the sensor's bands are {names}", file=file,
                                 entry="[sensor.noise]", field="bands")
        applied = [n in sel for n in names]
    if c["model"] == "snr":
        snr = _per_band(c["snr"], nb, "snr", file=file)
        if c["reference_radiance_w_m2_sr_um"] is None:
            lref = np.asarray(direct, dtype=np.float64) / math.pi        # white Lambertian facing the sun
            how_ref = "J / pi (white Lambertian facing the sun)"
        else:
            lref = _per_band(c["reference_radiance_w_m2_sr_um"], nb, "reference_radiance_w_m2_sr_um", file=file)
            how_ref = "scene"
        if c["reference_radiance_w_m2_sr_um"] is None and np.any(lref <= 0) and not np.any(snr <= 0):
            dark = [n for n, v in zip(names, lref) if v <= 0]
            raise SSMCInputError(f"the default reference radiance J/pi is 0 in band(s) {dark} (no direct "
                                 f"sun there, e.g. thermal bands): give reference_radiance_w_m2_sr_um",
                                 file=file, entry="[sensor.noise]", field="reference_radiance_w_m2_sr_um")
        if np.any(snr <= 0) or np.any(lref <= 0):
            raise SSMCInputError("SNR and reference radiance must be > 0 in every band", file=file,
                                 entry="[sensor.noise]", field="snr" if np.any(snr <= 0) else
                                 "reference_radiance_w_m2_sr_um")
        with np.errstate(over="ignore", under="ignore"):   # out of float64: 0 or inf, refused by check_model
            k = snr ** 2 / lref                                           # N_ref = SNR^2 electrons at L_ref
        extra = {"snr": snr.tolist(), "reference_radiance_w_m2_sr_um": lref.tolist(), "reference": how_ref}
    else:
        for key in ("aperture_diameter_m", "ifov_urad", "integration_time_s"):
            if c[key] is None:
                raise SSMCInputError("needed with model 'photon'", file=file, entry="[sensor.noise]", field=key)
        qe = _per_band(c["quantum_efficiency"], nb, "quantum_efficiency", file=file)
        dl = np.array([float(b.fwhm_um) for b in bands])                   # um
        lam = np.array([float(b.center_um) for b in bands]) * 1e-6         # m
        with np.errstate(over="ignore", under="ignore"):   # out of float64: 0 or inf, refused by check_model
            area = np.pi * np.float64(c["aperture_diameter_m"]) ** 2 / 4.0    # m^2
            omega = (np.float64(c["ifov_urad"]) * 1e-6) ** 2                  # sr
            k = area * omega * dl * float(c["integration_time_s"]) * qe * lam / (H_PLANCK * C_LIGHT)
        extra = {"aperture_diameter_m": float(c["aperture_diameter_m"]), "ifov_urad": float(c["ifov_urad"]),
                 "integration_time_s": float(c["integration_time_s"]), "quantum_efficiency": qe.tolist()}
    check_model(k, c, names, applied, direct, lref if c["model"] == "snr" else None, file=file)
    step = None
    if c["quantise"]:
        if dn is None:
            raise SSMCInputError("quantise needs the [sensor.dn] table", file=file, entry="[sensor.noise]",
                                 field="quantise")
        sat = _per_band(dn["i_sat_w_m2_sr_um"], nb, "i_sat_w_m2_sr_um", file=file)
        step = ((sat - float(dn["i_min_w_m2_sr_um"])) / float(2 ** int(dn["bits"]) - 1)).tolist()
    sigma = None if c["mtf_nyquist"] is None else psf_sigma_px(c["mtf_nyquist"])
    return {"enabled": bool(c["enabled"]), "version": NOISE_VERSION, "seed": int(c["seed"]), "model": c["model"], **extra,
            "bands": names, "applied": applied, "electrons_per_radiance": k.tolist(),
            "read_noise_e": float(c["read_noise_e"]), "quantise": bool(c["quantise"]),
            "dn": ({k_: dn[k_] for k_ in ("i_min_w_m2_sr_um", "i_sat_w_m2_sr_um", "gamma", "bits")}
                   if c["quantise"] else None),
            "dn_step_w_m2_sr_um": step, "mtf_nyquist": c["mtf_nyquist"], "psf_sigma_px": sigma,
            "order": "PSF blur, Poisson shot noise (electrons = k L), Gaussian read noise, DN quantisation",
            "draws": (f"counter-based Philox-4x64 per (seed, band, global row, column); shot noise: CDF inversion "
                      f"below {POISSON_INVERSION_MAX:g} e-, PTRS below {POISSON_NORMAL_MIN:g} e-, Cornish-Fisher "
                      f"quantile from {POISSON_NORMAL_MIN:g} e- (total variation <= {POISSON_CF_MISMATCH:g} from "
                      f"Poisson); PSF in float32"),
            "variance": "var(L) = L / k + (read_noise_e / k)^2 + step(L)^2 / 12 (W m^-2 sr^-1 um^-1)^2",
            "unit_k": "electrons per W m^-2 sr^-1 um^-1"}


#: nominal values of the photon model's factors (for naming the key that is out of scale)
_PHOTON_NOMINAL = {"aperture_diameter_m": 0.1, "ifov_urad": 20.0, "integration_time_s": 1e-3,
                   "quantum_efficiency": 0.8}


def _k_field(c, band: int) -> str:
    """The [sensor.noise] key that makes the electrons per radiance k out of range in `band`."""
    if c["model"] == "snr":
        snr = float(c["snr"][band] if isinstance(c["snr"], list) else c["snr"])
        bad_snr = not 0.0 < snr * snr < math.inf or snr * snr > MAX_ELECTRONS
        return "snr" if bad_snr or c["reference_radiance_w_m2_sr_um"] is None else "reference_radiance_w_m2_sr_um"
    qe = c["quantum_efficiency"]
    with np.errstate(over="ignore", under="ignore"):
        vals = {"aperture_diameter_m": float(np.pi * np.float64(c["aperture_diameter_m"]) ** 2 / 4.0),
                "ifov_urad": float((np.float64(c["ifov_urad"]) * 1e-6) ** 2),
                "integration_time_s": float(c["integration_time_s"]),
                "quantum_efficiency": float(qe[band] if isinstance(qe, list) else qe)}
    for key, v in vals.items():          # one factor that is itself 0 or infinite in float64
        if not 0.0 < v < math.inf:
            return key
    return max(_PHOTON_NOMINAL, key=lambda key: abs(math.log10(float(
        c[key][band] if isinstance(c[key], list) else c[key]) / _PHOTON_NOMINAL[key])))


def check_model(k, c, names, applied, direct, lref=None, *, file=None) -> None:
    """Refuse a noise model whose outputs would not be finite, meaningful float32 radiance (before any
    rendering: core.render.scene validates it with the scene's illumination). Per applied band, with k the
    electrons per radiance (e- per W m^-2 sr^-1 um^-1), r = read_noise_e (e-) and B the reference
    brightness (W m^-2 sr^-1 um^-1) = the larger of the SNR's reference radiance and J/pi (a white
    Lambertian surface facing the sun):
      - 0 < k < inf in float64 (an SNR^2 or an aperture area that under- or overflows gives 0 or
        inf: radiance 0/0 = NaN, or a Poisson draw of inf);
      - TAIL r finite in float64 (the electrons of a read-noise draw);
      - k B <= MAX_ELECTRONS (electrons at B: above it the shot noise is below half a float32 step,
        and numpy's Poisson draw fails for k L > 9.2e18 after the render);
      - B + TAIL (sigma(B) + 1/k) <= F32_MAX, sigma(B) = sqrt(B / k + (r / k)^2) the noise at B
        (radiance of TAIL standard deviations, or of TAIL electrons, must be a finite float32).
    Raises SSMCInputError naming the file, [sensor.noise] and the key."""
    direct = np.broadcast_to(np.asarray(direct, dtype=np.float64), (len(names),))
    r = float(c["read_noise_e"])
    unit = "W m^-2 sr^-1 um^-1"
    if not TAIL * r < math.inf:
        raise SSMCInputError(f"read noise {r:g} electrons rms is beyond float64 ({TAIL:g} sigma would overflow)",
                             file=file, entry="[sensor.noise]", field="read_noise_e")
    for b, name in enumerate(names):
        if not applied[b]:
            continue
        kb = float(k[b])
        if not 0.0 < kb < math.inf:
            raise SSMCInputError(
                f"band {name}: the electrons per radiance k = {kb:g} e- per {unit} (it under- or overflows "
                f"float64): the noisy radiance would be NaN or infinite; use values that give 0 < k < inf",
                file=file, entry="[sensor.noise]", field=_k_field(c, b))
        white = max(float(direct[b]) / math.pi, 0.0)
        B = max(white, float(lref[b]) if lref is not None else 0.0)
        what = ("the reference radiance" if lref is not None and float(lref[b]) >= white
                else "a white Lambertian surface facing the sun, J/pi")
        if B > 0.0 and not kb * B <= MAX_ELECTRONS:
            raise SSMCInputError(
                f"band {name}: {kb * B:.3g} electrons at {B:.4g} {unit} ({what}; k = {kb:.3g} e- per {unit}) "
                f"exceed {MAX_ELECTRONS:.3g}: the shot noise would be below half a float32 step of the "
                f"radiance (SNR above {math.sqrt(MAX_ELECTRONS):.3g}); lower the SNR or turn the noise off",
                file=file, entry="[sensor.noise]", field=_k_field(c, b))
        rk = r / kb
        sig = math.sqrt(B / kb + rk * rk) if rk < 1e150 else math.inf
        if not B + TAIL * (sig + 1.0 / kb) <= F32_MAX:
            read = rk >= max(1.0 / kb, math.sqrt(B / kb))
            raise SSMCInputError(
                f"band {name}: {TAIL:g} x the noise at {B:.4g} {unit} ({what}) is "
                f"{TAIL * (sig + 1.0 / kb):.3g} {unit} (read noise {rk:.3g}, one electron {1.0 / kb:.3g}): beyond "
                f"float32 ({F32_MAX:.3g}), the radiance would be infinite",
                file=file, entry="[sensor.noise]", field="read_noise_e" if read else _k_field(c, b))


def _quantise(L, dn):
    """L through paper Eq. 4.1-2 and back: the radiance at the level of its DN."""
    from ..files.outputs import digital_numbers
    i_min, gamma, full = float(dn["i_min_w_m2_sr_um"]), float(dn["gamma"]), float(2 ** int(dn["bits"]) - 1)
    i_sat = np.asarray(dn["i_sat_w_m2_sr_um"], dtype=np.float64)
    d = digital_numbers(L, i_min=i_min, i_sat=i_sat, gamma=gamma, bits=int(dn["bits"]))
    return i_min + (d / full) ** (1.0 / gamma) * (i_sat - i_min)


#: Philox-4x64 blocks (4 x 64-bit words) per pixel and band. Block 0: word 0 the shot noise's uniform
#: (the CDF inversion of a small mean, the Cornish-Fisher quantile of a large one, PTRS's fallback),
#: word 1 the read noise, words 2-3 PTRS's first uniform pair; block 1 (words 4-7): PTRS's second and
#: third pairs, generated only for the rows that need them (a mean in [POISSON_INVERSION_MAX,
#: POISSON_NORMAL_MIN) whose first attempt was rejected)
PIXEL_BLOCKS = 2
PIXEL_WORDS = 4 * PIXEL_BLOCKS
PTRS_ATTEMPTS = 3
_W_SHOT, _W_READ = 0, 1
#: mean electrons below which the shot noise is drawn by inverting the Poisson CDF at one uniform
#: (above: Hoermann's transformed rejection PTRS, numpy's own method for lam >= 10)
POISSON_INVERSION_MAX = 10.0
#: mean electrons from which the shot noise is the Cornish-Fisher quantile of the Poisson at one
#: uniform (`poisson_cornish_fisher`, a normal quantile corrected for the Poisson's skewness and
#: kurtosis), not PTRS: at the same uniform it equals the exact Poisson quantile
#: (scipy.stats.poisson.ppf) except in a fraction POISSON_CF_MISMATCH of the draws, where it is one
#: electron off (measured on 10^6 stratified uniforms: 3.0e-5 at 1000 electrons, 2e-6 at 10^4,
#: falling ~1/lam; never more than one electron): so the counts' distribution is within total
#: variation distance 3e-5 (at 1000 e-; bound POISSON_CF_MISMATCH) of Poisson(lam)
#: (tests/core/test_noisespeed_poisson.py)
POISSON_NORMAL_MIN = 1000.0
#: the bound stated above (total variation distance of the Cornish-Fisher counts from the Poisson,
#: lam >= POISSON_NORMAL_MIN)
POISSON_CF_MISMATCH = 5e-5
#: the version of the noise draws recorded in render.json's "noise" (1: issue #30's counter-based
#: draws, 8 words per pixel and band, PTRS above 10 electrons; 2: the Cornish-Fisher quantile from
#: 1000 electrons, the words by block, the PSF in float32)
NOISE_VERSION = 2
#: pixels per chunk of the draws (memory: PIXEL_WORDS x 8 B per pixel)
DRAW_CHUNK_PX = 1 << 18


def _block_start(block: int, col: int) -> int:
    """Philox's starting counter for `block` of the pixels from column `col` on: the counter of
    block b of column c is b 2^64 + c (the blocks of a row in two runs of counters), minus one
    (Philox increments before its first block)."""
    return ((int(block) << 64) + int(col) - 1) % (1 << 256)


def _row_key(seed: int, band: int, row: int) -> np.ndarray:
    return np.array([int(seed), (int(band) << 40) | int(row)], dtype=np.uint64)


def pixel_words(seed: int, band: int, row0: int, col0: int, shape, blocks=(0, 1), out=None) -> np.ndarray:
    """The random words (ny, nx, 4 x len(blocks)) uint64 of the pixels rows row0.., columns col0..
    of the WHOLE image in band `band`: numpy's counter-based Philox-4x64 with key (seed, band << 40
    | global row) and counter = block 2^64 + global column (one block of 4 words per pixel and
    block; `blocks` the ones asked, default both: PIXEL_WORDS words). A pixel's words depend on
    (seed, band, row, column) only, not on the window it is drawn in, so a tile draws the untiled
    image's noise (core.scale.scaleout). `out`: an array of that shape and dtype to fill (reused by
    `apply` chunk after chunk)."""
    ny, nx = shape
    blocks = tuple(int(b) for b in blocks)
    if out is None:
        out = np.empty((ny, nx, 4 * len(blocks)), np.uint64)
    elif out.shape != (ny, nx, 4 * len(blocks)) or out.dtype != np.uint64:
        raise ValueError(f"out: expected uint64 {(ny, nx, 4 * len(blocks))}, got {out.dtype} {out.shape}")
    for i in range(ny):
        key = _row_key(seed, band, int(row0) + i)
        for j, blk in enumerate(blocks):
            out[i, :, 4 * j:4 * j + 4] = np.random.Philox(key=key, counter=_block_start(blk, col0)).random_raw(
                nx * 4).reshape(nx, 4)
    return out


def _more_words(seed: int, band: int, row0: int, col0: int, nx: int):
    """For `poisson_from_words(more=)`: the block-1 words (m, 4) of the flat pixel indices `idx` of a
    window of width nx at (row0, col0): each row that holds one of them generated once, whole."""
    def more(idx):
        rows, cols = np.divmod(np.asarray(idx), nx)
        ur, inv = np.unique(rows, return_inverse=True)
        blk = np.empty((ur.size, nx, 4), np.uint64)
        for j, r in enumerate(ur):
            blk[j] = np.random.Philox(key=_row_key(seed, band, int(row0) + int(r)),
                                      counter=_block_start(1, col0)).random_raw(nx * 4).reshape(nx, 4)
        return blk[inv, cols]
    return more


def _uniform(w) -> np.ndarray:
    """Doubles in (0, 1) from 64-bit words: the top 53 bits, + half a step."""
    return ((np.asarray(w) >> np.uint64(11)).astype(np.float64) + 0.5) * (2.0 ** -53)


#: the normal quantile of the smallest uniform `_uniform` gives, 2^-54: 8.29 (the largest, 1 - 2^-54,
#: rounds to 1.0 in float64, whose quantile is infinite: `_normal` clips it at this)
Z_MAX = 8.292361075813597


def _normal(u) -> np.ndarray:
    """Standard normal quantiles of uniforms u in (0, 1], within +-Z_MAX."""
    from scipy.special import ndtri
    return np.clip(ndtri(np.asarray(u, dtype=np.float64)), -Z_MAX, Z_MAX)


def _poisson_invert(u, lam) -> np.ndarray:
    """The Poisson(lam) quantile at u in (0, 1) for small means: the smallest k with CDF(k) >= u,
    found from the mode k0 = floor(lam) (CDF(k0) = scipy.special.pdtr) by stepping the pmf
    recursion up or down (a few steps; vectorised over the pixels still moving)."""
    from scipy.special import gammaln, pdtr
    u = np.asarray(u, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    k = np.floor(lam)
    out = np.zeros(lam.shape)
    pos = lam > 0
    if not pos.any():
        return out
    lp, kp, up = lam[pos], k[pos], u[pos]
    F = pdtr(kp, lp)                                            # CDF(k0)
    p = np.exp(-lp + kp * np.log(lp) - gammaln(kp + 1.0))       # pmf(k0)
    down = up <= F                                               # the quantile is k0 or below
    i = np.flatnonzero(down)
    while i.size:                     # step down while CDF(k - 1) = F - p still reaches u
        go = (kp[i] > 0) & (up[i] <= F[i] - p[i])
        i = i[go]
        F[i] -= p[i]
        p[i] *= kp[i] / lp[i]
        kp[i] -= 1.0
    i = np.flatnonzero(~down)
    while i.size:                     # step up until CDF(k) reaches u (terms of 1e-300 add nothing)
        kp[i] += 1.0
        p[i] *= lp[i] / kp[i]
        F[i] += p[i]
        i = i[(up[i] > F[i]) & (p[i] > 1e-300)]
    out[pos] = kp
    return out


def _poisson_quantile(u, lam) -> np.ndarray:
    """The Poisson(lam) quantile at u in (0, 1) for any mean (the rare PTRS fallback): from the
    Cornish-Fisher guess lam + z sqrt(lam) + (z^2 - 1) / 6 (z = the normal quantile of u; within a
    step or two of the answer), stepped with the CDF itself (scipy.special.pdtr) until
    CDF(k - 1) < u <= CDF(k). (The pmf recursion loses all precision at lam ~ 1e14, and scipy's
    continuous inverse pdtrik takes milliseconds there or fails.)"""
    from scipy.special import ndtri, pdtr
    u = np.asarray(u, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    z = ndtri(u)
    k = np.maximum(np.floor(lam + z * np.sqrt(lam) + (z * z - 1.0) / 6.0), 0.0)
    i = np.flatnonzero(pdtr(k, lam) < u)
    for _ in range(10000):            # up: a step or two (bounded: CDF rounding at huge means)
        if not i.size:
            break
        k[i] += 1.0
        i = i[pdtr(k[i], lam[i]) < u[i]]
    i = np.flatnonzero(k > 0)
    i = i[pdtr(k[i] - 1.0, lam[i]) >= u[i]]
    for _ in range(10000):            # down while the CDF one below still reaches u
        if not i.size:
            break
        k[i] -= 1.0
        i = i[(k[i] > 0)]
        i = i[pdtr(k[i] - 1.0, lam[i]) >= u[i]]
    return k


def poisson_cornish_fisher(u, lam) -> np.ndarray:
    """The Poisson(lam) count at u in (0, 1) for large means (lam >= POISSON_NORMAL_MIN): the
    Cornish-Fisher expansion of its quantile, x = lam + z sqrt(lam) + (z^2 - 1) / 6
    - z (z^2 + 2) / (72 sqrt(lam)) (z the normal quantile of u; the terms of the Poisson's
    skewness lam^-1/2 and of its kurtosis and skewness squared, continuity-corrected), rounded to
    the count whose interval (k - 1/2, k + 1/2] holds x, at least 0. Error: POISSON_NORMAL_MIN's
    note."""
    lam = np.asarray(lam, dtype=np.float64)
    z = _normal(u)
    s = np.sqrt(lam)
    x = lam + s * z + (z * z - 1.0) / 6.0 - z * (z * z + 2.0) / (72.0 * s)
    return np.maximum(np.ceil(x - 0.5), 0.0)


def poisson_from_words(lam, words, more=None) -> np.ndarray:
    """Poisson(lam) counts (float64), each pixel's from its own words (`pixel_words`, (..., 8), or
    block 0 alone, (..., 4), with `more(flat indices) -> (m, 4)` giving the block-1 words of the
    pixels that need them): lam < POISSON_INVERSION_MAX by inverting the CDF at word 0
    (`_poisson_invert`, exact); lam >= POISSON_NORMAL_MIN the Cornish-Fisher quantile at word 0
    (`poisson_cornish_fisher`, within POISSON_CF_MISMATCH of Poisson); between, PTRS (Hoermann
    1993, as numpy's Generator.poisson) on the uniform pairs of words 2-3, 4-5, 6-7, the first
    accepted of PTRS_ATTEMPTS; a pixel whose attempts were all rejected (0.2-1.5 % of them, lam 1000
    to 10) by inverting the CDF (`_poisson_quantile`) at word 0, independent of words 2-7, so the
    mixture is exactly Poisson."""
    from scipy.special import gammaln
    lam = np.asarray(lam, dtype=np.float64)
    shape = lam.shape
    lam = lam.reshape(-1)
    words = np.asarray(words).reshape(lam.size, -1)
    out = np.empty(lam.shape)
    small = lam < POISSON_INVERSION_MAX
    big = lam >= POISSON_NORMAL_MIN
    if small.any():
        out[small] = _poisson_invert(_uniform(words[small, _W_SHOT]), lam[small])
    if big.all():
        out[:] = poisson_cornish_fisher(_uniform(words[:, _W_SHOT]), lam)
        return out.reshape(shape)
    if big.any():
        out[big] = poisson_cornish_fisher(_uniform(words[big, _W_SHOT]), lam[big])
    pix = np.flatnonzero(~small & ~big)               # the PTRS means, as flat pixel indices
    if pix.size:
        lm = lam[pix]
        res = np.zeros(lm.shape)
        idx = np.arange(lm.size)                  # the pixels still pending, shrinking per attempt
        w1 = None                                 # block-1 words (4-7) of the pixels after attempt 1
        for j in range(PTRS_ATTEMPTS):
            l_ = lm[idx]
            slam, loglam = np.sqrt(l_), np.log(l_)
            b = 0.931 + 2.53 * slam
            a = -0.059 + 0.02483 * b
            invalpha = 1.1239 + 1.1328 / (b - 3.4)
            vr = 0.9277 - 3.6224 / (b - 2.0)
            if j == 0:
                wu, wv = words[pix, 2], words[pix, 3]
            else:
                wu, wv = w1[:, 2 * j - 2], w1[:, 2 * j - 1]
            U = _uniform(wu) - 0.5
            V = _uniform(wv)
            us = 0.5 - np.abs(U)
            k = np.floor((2.0 * a / us + b) * U + l_ + 0.43)
            acc = (us >= 0.07) & (V <= vr)
            rest = ~acc & (k >= 0) & ~((us < 0.013) & (V > us))
            if rest.any():                        # the squeeze failed: the exact test
                kk = k[rest]
                acc[rest] = (np.log(V[rest]) + np.log(invalpha[rest]) - np.log(a[rest] / (us[rest] ** 2) + b[rest])
                             <= -l_[rest] + kk * loglam[rest] - gammaln(kk + 1.0))
            res[idx[acc]] = k[acc]
            idx = idx[~acc]
            if idx.size == 0:
                break
            if j == 0:                            # the pixels rejected once: their block-1 words
                if words.shape[1] >= PIXEL_WORDS:
                    w1 = words[pix[idx], 4:8]
                elif more is not None:
                    w1 = np.asarray(more(pix[idx]), dtype=np.uint64).reshape(idx.size, 4)
                else:
                    raise ValueError("PTRS needs block 1's words: pass all PIXEL_WORDS words or more=")
            else:
                w1 = w1[~acc]
        if idx.size:                              # every attempt rejected: invert the CDF at word 0
            res[idx] = _poisson_quantile(_uniform(words[pix[idx], _W_SHOT]), lm[idx])
        out[pix] = res
    return out.reshape(shape)


def apply(radiance, model: dict, *, progress=None, origin=(0, 0)) -> np.ndarray:
    """The noisy at-sensor radiance (ny, nx, nb) for the resolved `model` (model_for); the input is
    not changed. Bands not applied are returned as they are. `origin`: (row, column) of
    radiance[0, 0] in the whole image. Every random draw is a function of (seed, band, global row,
    global column) (`pixel_words`) and the PSF of a pixel a function of its (2R+1)^2 neighbours
    (`blur` in float32, R = psf_radius_px): a window of the image with R px of halo (clipped at the
    image's edges) gives the untiled image's noisy pixels bit for bit (core.scale.scaleout tiles)."""
    L = np.array(radiance, dtype=np.float64, copy=True)
    if not model["enabled"]:
        return L
    seed = int(model["seed"])
    r0, c0 = (int(v) for v in origin)
    k_all = np.asarray(model["electrons_per_radiance"], dtype=np.float64)
    sigma = model["psf_sigma_px"]
    read = float(model["read_noise_e"])
    ny, nx, nb = L.shape
    rows_per = max(1, DRAW_CHUNK_PX // max(1, nx))
    buf = np.empty((min(rows_per, ny), nx, 4), np.uint64)      # block 0's words, chunk after chunk
    for b in range(nb):
        if not model["applied"][b]:
            continue
        k = float(k_all[b])
        if sigma:
            x = blur(np.nan_to_num(L[..., b].astype(np.float32), nan=0.0), float(sigma), dtype=np.float32)
            lam = np.maximum(x, np.float32(0.0)).astype(np.float64) * k          # mean electrons
        else:
            lam = np.maximum(np.nan_to_num(L[..., b], nan=0.0), 0.0) * k
        for i0 in range(0, ny, rows_per):
            i1 = min(ny, i0 + rows_per)
            w = pixel_words(seed, b, r0 + i0, c0, (i1 - i0, nx), blocks=(0,), out=buf[:i1 - i0])
            e = poisson_from_words(lam[i0:i1], w, more=_more_words(seed, b, r0 + i0, c0, nx))   # electrons
            if read > 0:
                e += read * _normal(_uniform(w[..., _W_READ]))
            L[i0:i1, :, b] = e / k
        if progress is not None:
            progress((b + 1) / nb, f"noise: band {b + 1}/{nb}")
    if model["quantise"]:
        dn = dict(model["dn"])
        ap = np.asarray(model["applied"], bool)
        L[..., ap] = _quantise(L[..., ap], {**dn, "i_sat_w_m2_sr_um": np.broadcast_to(
            np.asarray(dn["i_sat_w_m2_sr_um"], dtype=np.float64), (nb,))[ap]})
    return L


def variance(L, model: dict | None, *, floor=None) -> np.ndarray:
    """Noise variance (W m^-2 sr^-1 um^-1)^2 at radiance L (..., nb) under `model` (module doc).
    Bands the model does not apply to (or model None / disabled) get `floor` (per band or scalar;
    required then: a classifier needs a variance in every band)."""
    L = np.asarray(L, dtype=np.float64)
    nb = L.shape[-1]
    out = np.zeros(L.shape)
    applied = np.zeros(nb, bool)
    if model is not None and model.get("enabled"):
        applied = np.asarray(model["applied"], bool)
        k = np.asarray(model["electrons_per_radiance"], dtype=np.float64)
        out = np.maximum(L, 0.0) / k + (float(model["read_noise_e"]) / k) ** 2
        if model.get("quantise"):
            dn = model["dn"]
            gamma, full = float(dn["gamma"]), float(2 ** int(dn["bits"]) - 1)
            i_min = float(dn["i_min_w_m2_sr_um"])
            i_sat = np.broadcast_to(np.asarray(dn["i_sat_w_m2_sr_um"], dtype=np.float64), (nb,))
            x = np.clip((L - i_min) / (i_sat - i_min), 1e-12, 1.0)
            step = (i_sat - i_min) / (gamma * full) * x ** (1.0 / gamma - 1.0)   # dI/dDN of Eq. 4.1-2
            out = out + step ** 2 / 12.0
    if not applied.all():
        if floor is None:
            raise SSMCInputError("no noise model for some bands: give a noise floor", field="noise")
        fl = np.broadcast_to(np.asarray(floor, dtype=np.float64), (nb,))
        out = np.where(applied, out, fl)
    return out

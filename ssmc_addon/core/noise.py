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
   electrons ~ Poisson(k L).
3. Read noise: + Normal(0, read_noise_e) electrons; back to radiance L' = electrons / k.
4. Quantisation (optional): L' through the DN step of `[sensor.dn]` (paper Eq. 4.1-2: DN, then
   back to the radiance at that DN's level), variance step^2 / 12.

The variance the classifier uses (core.classify), in (W m^-2 sr^-1 um^-1)^2:
    var(L) = L / k + (read_noise_e / k)^2 + step(L)^2 / 12.
Seeded (numpy PCG64 from `seed`): the same scene gives the same noisy pixels. The whole model, its
per-band coefficients and the seed go into render.json under "noise" (`describe`), so an image
carries its own noise model.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import SSMCInputError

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
#: mean electrons above which `apply` draws the shot noise as Normal(lam, sqrt(lam)) (numpy's Poisson
#: refuses lam above ~9.2e18)
POISSON_LAM_MAX = 1e18
#: standard deviations (and electrons) of headroom that must stay finite in float32 (a Gaussian
#: beyond 10 sigma: probability 1.5e-23 per pixel)
TAIL = 10.0

#: the [sensor.noise] keys' defaults (core.scene.SCHEMA holds the same keys with docs and bounds)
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


def blur(x, sigma_px: float) -> np.ndarray:
    """x (ny, nx) through the Gaussian PSF of `psf_sigma_px`, applied as its transfer function
    exp(-2 pi^2 sigma^2 f^2) in the discrete Fourier domain (a sampled Gaussian kernel of sigma < 1 px
    would not give the stated MTF at Nyquist: it aliases); the image is padded by its edge values
    (4 sigma + 2 px) so that the borders do not wrap round."""
    x = np.asarray(x, dtype=np.float64)
    p = int(math.ceil(4.0 * sigma_px)) + 2
    xp = np.pad(x, p, mode="edge")
    fy = np.fft.fftfreq(xp.shape[0])[:, None]
    fx = np.fft.rfftfreq(xp.shape[1])[None, :]
    H = np.exp(-2.0 * math.pi ** 2 * sigma_px ** 2 * (fx ** 2 + fy ** 2))
    y = np.fft.irfft2(np.fft.rfft2(xp) * H, s=xp.shape)
    return y[p:p + x.shape[0], p:p + x.shape[1]]


def model_for(cfg: dict, bands, direct, *, dn=None, file=None) -> dict:
    """The resolved noise model (JSON-able, recorded in render.json) for the [sensor.noise] table
    `cfg` (defaults: DEFAULTS), core.spectral.BandSet `bands`, direct irradiance J per band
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
    return {"enabled": bool(c["enabled"]), "seed": int(c["seed"]), "model": c["model"], **extra,
            "bands": names, "applied": applied, "electrons_per_radiance": k.tolist(),
            "read_noise_e": float(c["read_noise_e"]), "quantise": bool(c["quantise"]),
            "dn": ({k_: dn[k_] for k_ in ("i_min_w_m2_sr_um", "i_sat_w_m2_sr_um", "gamma", "bits")}
                   if c["quantise"] else None),
            "dn_step_w_m2_sr_um": step, "mtf_nyquist": c["mtf_nyquist"], "psf_sigma_px": sigma,
            "order": "PSF blur, Poisson shot noise (electrons = k L), Gaussian read noise, DN quantisation",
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
    rendering: core.scene validates it with the scene's illumination). Per applied band, with k the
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
    from .outputs import digital_numbers
    i_min, gamma, full = float(dn["i_min_w_m2_sr_um"]), float(dn["gamma"]), float(2 ** int(dn["bits"]) - 1)
    i_sat = np.asarray(dn["i_sat_w_m2_sr_um"], dtype=np.float64)
    d = digital_numbers(L, i_min=i_min, i_sat=i_sat, gamma=gamma, bits=int(dn["bits"]))
    return i_min + (d / full) ** (1.0 / gamma) * (i_sat - i_min)


def apply(radiance, model: dict, *, progress=None) -> np.ndarray:
    """The noisy at-sensor radiance (ny, nx, nb) for the resolved `model` (model_for); the input is
    not changed. Bands not applied are returned as they are. Deterministic for a given seed."""
    L = np.array(radiance, dtype=np.float64, copy=True)
    if not model["enabled"]:
        return L
    rng = np.random.Generator(np.random.PCG64(int(model["seed"])))
    k_all = np.asarray(model["electrons_per_radiance"], dtype=np.float64)
    sigma = model["psf_sigma_px"]
    nb = L.shape[-1]
    for b in range(nb):
        if not model["applied"][b]:
            continue
        x = np.nan_to_num(L[..., b], nan=0.0)
        if sigma:
            x = blur(x, float(sigma))
        k = float(k_all[b])
        lam = np.maximum(x, 0.0) * k                                     # mean electrons
        big = lam > POISSON_LAM_MAX
        if not big.any():
            e = rng.poisson(lam).astype(np.float64)                      # shot noise (electrons)
        else:   # numpy's Poisson refuses lam > ~9.2e18 (a pixel far above the checked brightness,
            # e.g. a large path radiance): there Normal(lam, sqrt(lam)), relative skewness < 1e-9
            e = np.empty(lam.shape)
            e[~big] = rng.poisson(lam[~big])
            e[big] = lam[big] + np.sqrt(lam[big]) * rng.standard_normal(int(big.sum()))
        if model["read_noise_e"] > 0:
            e += rng.normal(0.0, model["read_noise_e"], size=e.shape)
        L[..., b] = e / k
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

"""core.render.bandkernel: equal to core.physics.hapke.evaluate (1e-12 relative) over random and extreme geometries
and materials, every H choice and quantity; zero for facets turned away; the sky table's error;
band_radiance against a reference assembled from the core's own functions."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ssmc_addon.core.render import bandkernel as bk
from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles, geometry_from_vectors
from ssmc_addon.core.physics.hfunc import H_METHODS
from ssmc_addon.core.physics.illumination import BandIllumination
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.physics.spectral import BandSet
from ssmc_addon.errors import SSMCInputError
from tests.core.test_physics_properties import edge_sweep

pytestmark = pytest.mark.core
RTOL = 1e-12
FIELDS = ("diffuse", "specular", "thermal", "total")


def assert_equal_where_lit(a: hapke.Terms, b: hapke.Terms, geom, rtol=RTOL):
    """b equals a to rtol where mu0 > 0 and mu > 0 (atol: rtol x the band's largest |value|, for
    values that are 0 up to cancellation)."""
    lit = (np.asarray(geom.mu0) > 0) & (np.asarray(geom.mu) > 0)
    assert a.included == b.included and a.unit == b.unit and a.quantity == b.quantity
    for f in FIELDS:
        A, B = getattr(a, f), getattr(b, f)
        assert A.shape == B.shape
        A, B = A[lit], B[lit]
        scale = np.max(np.abs(A), axis=0, initial=0.0)
        np.testing.assert_array_less(np.abs(A - B), rtol * np.abs(A) + rtol * scale + 1e-300,
                                     err_msg=f"term {f}")


def random_geometry(rng, n):
    return geometry_from_angles(rng.uniform(0, 90, n), rng.uniform(0, 90, n), rng.uniform(0, 180, n))


MATERIALS = {
    "paper smooth": dict(xi=-0.2),
    "xi per band": dict(xi=[-0.5, -0.1, 0.0, 0.3, 0.6]),
    "dhg per band c": dict(phase="dhg", b=0.3, c=[-1.0, -0.2, 0.0, 0.5, 1.0]),
    "dhg per band b": dict(phase="dhg", b=[0.0, 0.2, 0.5, 0.9, 0.99], c=0.3),
    "specular smith": dict(xi=0.1, s=5.0, n=1.5),
    "specular n per band, paper masking": dict(xi=0.1, s=5.0, n=[1.2, 1.5, 2.0, 3.0, 9.0], specular_masking="paper"),
    "rough + normalised specular": dict(xi=0.1, theta_bar_deg=25.0, s=20.0, specular_norm="normalised"),
    "rough 60, no opposition": dict(xi=-0.3, theta_bar_deg=60.0, h=0.0),
    "full, T": dict(xi=-0.2, theta_bar_deg=20.0, s=5.0, n=1.5, temperature_k=300.0),
}


@pytest.mark.parametrize("h_function", H_METHODS)
@pytest.mark.parametrize("name", list(MATERIALS))
def test_equals_hapke_evaluate_random(name, h_function):
    rng = np.random.default_rng(abs(hash(name)) % 2 ** 32)
    g = random_geometry(rng, 3000)
    kw = dict(w=[0.0, 0.2, 0.5, 0.9, 1.0], h=0.05, b0=[0.0, 0.5, 1.0, 2.0, 5.0])
    kw.update(MATERIALS[name])
    p = HapkeParams(**kw)
    for q in hapke.QUANTITIES:
        extra = {}
        if q == "radiance":
            extra = dict(irradiance=[1000.0, 1500.0, 900.0, 300.0, 50.0], temperature_k=310.0,
                         wavelength_um=[0.5, 1.0, 3.5, 8.0, 11.0])
        a = hapke.evaluate(p, g, h_function=h_function, quantity=q, **extra)
        b = bk.evaluate(p, g, h_function=h_function, quantity=q, **extra)
        assert_equal_where_lit(a, b, g)


def test_equals_hapke_evaluate_on_the_notes_section5_edges():
    """The deterministic corner sweep of test_physics_properties (subnormal, zero, grazing, 180
    deg, w = 0 and 1, xi -> +-1, s = 0 .. 1e12, h = 0 .. 1e300, theta-bar 0 .. 60), no floating-
    point error raised and the same values where lit."""
    n = 0
    with np.errstate(all="raise", under="ignore"):
        for g, p, hf, _case in edge_sweep():
            n += 1
            for q in ("r", "reff", "radiance"):
                extra = dict(irradiance=1e3, temperature_k=1e4, wavelength_um=[0.5, 1, 2, 4, 10]) \
                    if q == "radiance" else {}
                a = hapke.evaluate(p, g, h_function=hf, quantity=q, **extra)
                b = bk.evaluate(p, g, h_function=hf, quantity=q, **extra)
                for f in FIELDS:
                    assert np.all(np.isfinite(getattr(b, f)))
                assert_equal_where_lit(a, b, g)
    assert n == 126


def test_brdf_bands_equals_the_term_functions():
    rng = np.random.default_rng(3)
    g = random_geometry(rng, 500)
    p = HapkeParams(w=rng.uniform(0, 1, 4), h=0.1, xi=0.2, theta_bar_deg=15.0, s=3.0)
    fd, fs = bk.brdf_bands(p, g)
    lit = (g.mu0 > 0) & (g.mu > 0)
    np.testing.assert_allclose(fd[lit], hapke.diffuse_brdf(p, g)[lit], rtol=RTOL)
    np.testing.assert_allclose(fs[lit], hapke.specular_brdf(p, g)[lit], rtol=RTOL)


@pytest.mark.parametrize("h_function", H_METHODS)
def test_zero_for_facets_turned_away(h_function):
    """Sun below the facet's horizon (mu0 <= 0) or viewer behind it (mu <= 0): every reflected
    term is 0 in every quantity (docs/physics.md; issue #12 item 16)."""
    n = np.array([0.0, 0.0, 1.0])
    sun_up = np.array([0.5, 0.0, 0.866])
    view_up = np.array([-0.3, 0.2, 0.93])
    cases = [(sun_up, np.array([0.0, 0.0, -1.0])),             # viewer below
             (sun_up, np.array([1.0, 0.0, -1e-9])),            # viewer just below the horizon
             (np.array([0.5, 0.0, -0.866]), view_up),           # sun below
             (np.array([0.0, 1.0, 0.0]), view_up)]              # sun exactly on the horizon
    p = HapkeParams(w=[0.5, 0.9], h=0.06, xi=-0.2, s=5.0, theta_bar_deg=10.0)
    for to_sun, to_view in cases:
        g = geometry_from_vectors(n, to_sun, to_view)
        for q in hapke.QUANTITIES:
            extra = dict(irradiance=1000.0) if q == "radiance" else {}
            t = bk.evaluate(p, g, h_function=h_function, quantity=q, **extra)
            assert np.all(t.diffuse == 0.0) and np.all(t.specular == 0.0) and np.all(t.total == 0.0), (q, to_sun, to_view)


def test_per_sample_planck_and_shapes():
    rng = np.random.default_rng(5)
    g = geometry_from_angles(rng.uniform(0, 80, (4, 6)), rng.uniform(0, 80, (4, 6)), rng.uniform(0, 180, (4, 6)))
    p = HapkeParams(w=[0.3, 0.6], h=0.05)
    planck = rng.uniform(1, 10, (4, 6, 2))
    a = hapke.evaluate(p, g, quantity="radiance", irradiance=[100.0, 200.0], temperature_k=300.0, planck=planck)
    b = bk.evaluate(p, g, quantity="radiance", irradiance=[100.0, 200.0], temperature_k=300.0, planck=planck)
    assert b.total.shape == (4, 6, 2)
    assert_equal_where_lit(a, b, g)


@pytest.mark.parametrize("bad,field", [(dict(h_function="nope"), "h_function"), (dict(quantity="x"), "quantity"),
                                       (dict(temperature_k=300.0), "temperature"),
                                       (dict(quantity="radiance"), "irradiance"),
                                       (dict(quantity="radiance", irradiance=1.0, temperature_k=300.0), "wavelength_um")])
def test_bad_arguments_as_hapke_evaluate(bad, field):
    p = HapkeParams(w=[0.3, 0.6], h=0.05)
    g = geometry_from_angles(30.0, 20.0, 10.0)
    with pytest.raises(SSMCInputError) as exc:
        bk.evaluate(p, g, **bad)
    assert exc.value.field == field


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=60)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=4), st.floats(0.0, 2.0), st.floats(-0.99, 0.99),
       st.floats(0.0, 60.0), st.one_of(st.none(), st.floats(0.0, 100.0)), st.sampled_from(H_METHODS),
       st.integers(0, 2 ** 31 - 1))
def test_property_equal_finite_nonnegative(w, h, xi, tb, s, hf, seed):
    kw = dict(w=w, h=h, xi=xi, theta_bar_deg=tb)
    if s is not None:
        kw["s"] = s
    p = HapkeParams(**kw)
    g = random_geometry(np.random.default_rng(seed), 64)
    a = hapke.evaluate(p, g, h_function=hf)
    b = bk.evaluate(p, g, h_function=hf)
    assert np.all(np.isfinite(b.total)) and np.all(b.total >= 0)
    assert_equal_where_lit(a, b, g)


# ---------------------------------------------------------------------------- sky table
SKY_MATERIALS = [HapkeParams(w=[0.05, 0.4, 0.8, 0.99], h=0.06, xi=-0.2),
                 HapkeParams(w=[0.3, 0.7], h=0.02, b0=1.0, xi=0.3, theta_bar_deg=25.0, s=5.0),
                 HapkeParams(w=[0.5], h=0.1, phase="dhg", b=0.4, c=0.6, s=1.0, specular_norm="normalised")]


@pytest.mark.parametrize("k", range(len(SKY_MATERIALS)))
def test_sky_table_against_direct_r_hd(k):
    """q(mu) from the table vs r_hd/pi computed directly (hapke.hemispherical_directional_r):
    |error| <= SKY_TABLE_MAX_ERROR x max q, at random mu and at the nodes' midpoints."""
    p = SKY_MATERIALS[k]
    tab = bk.sky_table(p)
    rng = np.random.default_rng(k)
    # (mu = 0 exactly, a facet seen edge-on, gets no sky in band_radiance: the table holds the limit)
    t = np.concatenate([rng.uniform(0, 1, 40), (np.arange(64) + 0.5)[::8] / 64, [1e-4, 1.0]])
    mu = t * t
    direct = hapke.hemispherical_directional_r(p, mu) / math.pi
    err = np.max(np.abs(tab(mu) - direct), axis=0) / np.max(direct, axis=0)
    assert np.all(err <= bk.SKY_TABLE_MAX_ERROR), err


@pytest.mark.parametrize("n", [1.5, [1.3, 1.6, 2.5]])
def test_r_hd_nodes_equal_hemispherical_directional_r(n):
    """The table's nodes: the same quadrature as hapke.hemispherical_directional_r, this module's BRDF."""
    p = HapkeParams(w=[0.2, 0.6, 0.95], h=0.05, xi=-0.2, theta_bar_deg=20.0, s=5.0, n=n)
    mu = np.array([0.01, 0.3, 0.7, 1.0])
    seen = []
    got = bk._hemi_r_hd(p, mu, "exact", 32, 32, progress=seen.append)
    np.testing.assert_allclose(got, hapke.hemispherical_directional_r(p, mu, n_mu=32, n_psi=32), rtol=1e-12)
    assert seen and seen[-1] == 1.0


# ---------------------------------------------------------------------------- band_radiance
def _reference_radiance(mats, codes, normal, to_sun, to_view, vis, svf, bands, il, temperature_k=None):
    """Per sample: J r vis (hapke.evaluate, masked where turned away) + E_sky r_hd(mu)/pi V_d
    (hapke.hemispherical_directional_r at the sample's mu) + thermal (evaluate)."""
    n, nb = codes.shape[0], len(bands)
    out = np.zeros((n, nb))
    wl = [b.center_um for b in bands]
    for c, p in mats.items():
        sel = np.nonzero(codes == c)[0]
        if sel.size == 0:
            continue
        g = geometry_from_vectors(normal[sel], to_sun[sel], to_view[sel])
        t = temperature_k if temperature_k is not None else p.temperature_k
        terms = hapke.evaluate(p, g, quantity="radiance", irradiance=il.direct, temperature_k=t,
                               wavelength_um=wl if t is not None else None)
        lit = ((g.mu0 > 0) & (g.mu > 0))[:, None]
        refl = np.where(lit, terms.diffuse + terms.specular, 0.0) * vis[sel, None]
        sky = il.sky * hapke.hemispherical_directional_r(p, g.mu) / math.pi * (svf[sel] * (g.mu > 0))[:, None]
        out[sel] = refl + sky + terms.thermal
    return out


def _scene(rng, n):
    normal = rng.normal(size=(n, 3)) * [0.4, 0.4, 1.0]
    normal[:, 2] = np.abs(normal[:, 2])
    to_sun = np.array([0.3, -0.4, 0.8])
    to_view = rng.normal(size=(n, 3)) * [0.2, 0.2, 1.0]
    to_view[:, 2] = np.abs(to_view[:, 2])
    to_view[:3] = [[0, 0, -1.0], [1, 0, 0.0], [0.2, 0.1, 0.9]]
    return normal, to_sun, to_view


def test_band_radiance_against_the_core_reference():
    rng = np.random.default_rng(11)
    n = 160
    bands = BandSet.gaussian([0.45, 0.55, 0.65, 0.85, 1.6], [0.06, 0.06, 0.06, 0.1, 0.1])
    nb = len(bands)
    mats = {1: HapkeParams(w=rng.uniform(0.1, 0.9, nb), h=0.06, xi=-0.2, s=5.0),
            4: HapkeParams(w=rng.uniform(0.1, 0.9, nb), h=0.03, xi=rng.uniform(-0.3, 0.3, nb), theta_bar_deg=20.0,
                           temperature_k=320.0)}
    codes = rng.choice([-1, 1, 4], n)
    normal, to_sun, to_view = _scene(rng, n)
    vis = rng.uniform(0, 1, n)
    svf = rng.uniform(0.3, 1, n)
    il = BandIllumination(direct=rng.uniform(200, 1800, nb), sky=rng.uniform(20, 300, nb), source="test")
    got = bk.band_radiance(mats, codes, normal, to_sun, to_view, vis, svf, bands, il,
                           blocking=bk.Blocking(chunk_samples=97))
    ref = _reference_radiance(mats, codes, normal, np.broadcast_to(to_sun, (n, 3)), to_view, vis, svf, bands, il)
    assert np.all(got[codes < 0] == 0.0)
    # the only difference: the sky table's interpolation (<= SKY_TABLE_MAX_ERROR x max q, q <= 1/pi)
    sky_bound = bk.SKY_TABLE_MAX_ERROR * il.sky / math.pi + 1e-12 * np.abs(ref)
    np.testing.assert_array_less(np.abs(got - ref), sky_bound + 1e-300)
    # without the sky term: equal to rounding
    no_sky = bk.band_radiance(mats, codes, normal, to_sun, to_view, vis, svf, bands, il,
                              terms=("diffuse", "specular", "thermal"))
    il0 = BandIllumination(direct=il.direct, sky=np.zeros(nb), source="test")
    ref0 = _reference_radiance(mats, codes, normal, np.broadcast_to(to_sun, (n, 3)), to_view, vis, svf, bands, il0)
    np.testing.assert_allclose(no_sky, ref0, rtol=1e-12, atol=1e-12 * np.max(ref0))
    # temperature override and pixel averaging
    over = bk.band_radiance(mats, codes, normal, to_sun, to_view, vis, svf, bands, il, temperature_k=250.0,
                            samples_per_pixel=4, blocking=bk.Blocking(chunk_samples=40))
    ref_over = _reference_radiance(mats, codes, normal, np.broadcast_to(to_sun, (n, 3)), to_view, vis, svf, bands, il,
                                   temperature_k=250.0)
    ref_px = ref_over.reshape(-1, 4, nb).mean(axis=1)
    np.testing.assert_array_less(np.abs(over - ref_px), bk.SKY_TABLE_MAX_ERROR * il.sky / math.pi
                                 + 1e-12 * np.abs(ref_px) + 1e-300)


def test_band_radiance_terms_add_up():
    rng = np.random.default_rng(12)
    n = 50
    bands = BandSet.gaussian([0.5, 2.2, 10.0], [0.05, 0.1, 0.5])
    mats = {2: HapkeParams(w=[0.3, 0.5, 0.2], h=0.06, xi=-0.2, s=5.0, temperature_k=300.0)}
    codes = np.full(n, 2)
    normal, to_sun, to_view = _scene(rng, n)
    il = BandIllumination(direct=np.array([1500.0, 80.0, 0.0]), sky=np.array([200.0, 5.0, 0.0]), source="test")
    args = (mats, codes, normal, to_sun, to_view, None, None, bands, il)
    total = bk.band_radiance(*args)
    parts = sum(bk.band_radiance(*args, terms=(t,)) for t in bk.TERMS)
    np.testing.assert_allclose(total, parts, rtol=1e-13, atol=1e-13 * total.max())
    # samples seen from behind (sample 0 at least): only their thermal term (unmasked, as the shaders)
    th = bk.band_radiance(*args, terms=("thermal",))
    behind = np.sum(normal * to_view, axis=1) <= 0
    assert behind[0] and np.all(th[behind] == total[behind]) and np.all(th[~behind, :2] < total[~behind, :2])
    f32 = bk.band_radiance(*args, out_dtype=np.float32)
    assert f32.dtype == np.float32


def test_band_radiance_flat_lambert_calibration():
    """A Lambertian-like isotropic scatterer seen at nadir under a zenith sun, sky off: L = J r,
    r from the closed form of paper Eq. 2 (w/4pi) mu0/(mu0+mu) [1 + H(mu0)H(mu) - 1] with h = 0."""
    from ssmc_addon.core.physics.hfunc import H
    bands = BandSet.gaussian([0.55], [0.05])
    p = HapkeParams(w=[0.6], h=0.0)
    il = BandIllumination(direct=np.array([1000.0]), sky=np.array([0.0]), source="test")
    L = bk.band_radiance({0: p}, np.array([0]), np.array([[0, 0, 1.0]]), np.array([0, 0, 1.0]),
                         np.array([[0, 0, 1.0]]), None, None, bands, il)
    r = 0.6 / (4 * math.pi) * 0.5 * (H(1.0, 0.6) ** 2)
    assert L[0, 0] == pytest.approx(1000.0 * r, rel=1e-12)


@pytest.mark.parametrize("change,field", [
    (dict(codes=np.array([7, 7])), "code"),
    (dict(codes=np.array([1.0, 1.0])), "codes"),
    (dict(terms=("diffuse", "halo")), "terms"),
    (dict(vis=np.array([0.5, 1.5])), "vis"),
    (dict(svf=np.array([0.5])), "svf"),
    (dict(normal=np.array([[0, 0, np.nan], [0, 0, 1.0]])), "normal"),
    (dict(samples_per_pixel=3), "samples_per_pixel"),
    (dict(illumination=BandIllumination(direct=np.ones(3), sky=np.ones(3), source="x")), "illumination"),
])
def test_band_radiance_bad_input_names_the_field(change, field):
    bands = BandSet.gaussian([0.5, 0.6], [0.05, 0.05])
    kw = dict(materials_by_code={1: HapkeParams(w=[0.3, 0.4], h=0.05)}, codes=np.array([1, 1]),
              normal=np.array([[0, 0, 1.0]] * 2), to_sun=np.array([0, 0, 1.0]), to_view=np.array([[0, 0, 1.0]] * 2),
              vis=None, svf=None, bands=bands,
              illumination=BandIllumination(direct=np.ones(2), sky=np.ones(2), source="x"))
    kw.update(change)
    with pytest.raises(SSMCInputError) as exc:
        bk.band_radiance(**kw)
    assert exc.value.field == field


def test_band_radiance_threads_and_chunks_do_not_change_the_result():
    rng = np.random.default_rng(21)
    n = 300
    bands = BandSet.gaussian([0.45, 0.55, 0.65], [0.06, 0.06, 0.06])
    mats = {1: HapkeParams(w=[0.2, 0.4, 0.6], h=0.06, xi=-0.2, s=5.0),
            2: HapkeParams(w=[0.5, 0.5, 0.7], h=0.02, xi=0.1, theta_bar_deg=30.0)}
    codes = rng.choice([1, 2], n)
    normal, to_sun, to_view = _scene(rng, n)
    il = BandIllumination(direct=np.array([1500.0, 1600.0, 1400.0]), sky=np.array([200.0, 150.0, 100.0]), source="t")
    args = (mats, codes, normal, to_sun, to_view, rng.uniform(0, 1, n), rng.uniform(0, 1, n), bands, il)
    seen = []
    one = bk.band_radiance(*args, blocking=bk.Blocking(chunk_samples=8192))
    many = bk.band_radiance(*args, blocking=bk.Blocking(chunk_samples=30, threads=2), progress=seen.append)
    np.testing.assert_array_equal(one, many)
    assert seen[-1] == 1.0 and len(seen) == 10 and seen == sorted(seen)
    with pytest.raises(SSMCInputError) as exc:
        bk.band_radiance(*args, blocking=bk.Blocking(threads=0))
    assert exc.value.field == "blocking.threads"


@pytest.mark.parametrize("h_function", H_METHODS)
def test_kernel_H_is_hfunc_H(h_function):
    """The per-band H of the kernel: bit for bit hfunc.H_bands for the exact method (the same fine
    columns, gathered as rows; their error against the quadrature is hfunc's EXACT_MAX_ABS_ERROR),
    and the closed forms to rounding."""
    from ssmc_addon.core.physics import hfunc
    rng = np.random.default_rng(8)
    w = np.concatenate([[0.0, 1e-12, 0.5, 1 - 1e-12, 1.0], rng.uniform(0, 1, 11)])
    x = np.concatenate([[0.0, 1e-300, 1e-8, 0.5, 1.0], rng.uniform(0, 1, 200)])
    mat = bk._material(HapkeParams(w=w, h=0.0), h_function)
    out = np.empty((x.size, w.size))
    got = mat.H(mat.h_index(x), out, np.empty_like(out))
    ref = hfunc.H_bands(x, w, h_function)
    if h_function == "exact":
        assert np.array_equal(got, ref)
        quad = hfunc.H_exact_quadrature(x[:, None], w[None, :])
        assert np.max(np.abs(got - quad)) <= hfunc.EXACT_MAX_ABS_ERROR
    else:
        np.testing.assert_allclose(got, ref, rtol=1e-14)


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=40)
@given(st.integers(0, 2 ** 31 - 1), st.one_of(st.just(0.0), st.floats(1e-9, 60.0)),
       st.one_of(st.none(), st.floats(0.0, 1e6)), st.sampled_from(H_METHODS), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_property_band_radiance_finite_nonnegative(seed, tb, s, hf, vis, svf):
    """Any directions (including zero, grazing, below the facet), visibility and sky view: finite and >= 0.

    theta-bar as in test_physics_properties (0 or >= 1e-9 deg): below ~1e-150 deg
    hapke.roughness_shadowing divides by an underflowed eta(i) eta(e) where the sun and the viewer
    are both exactly on the facet's horizon (a RuntimeWarning; the value is masked to 0)."""
    rng = np.random.default_rng(seed)
    n = 24
    vecs = rng.normal(size=(3, n, 3))
    vecs[:, :3] = [[0, 0, 0], [1, 0, 0], [0, 0, -1]]          # zero, horizontal, downward
    kw = dict(w=rng.uniform(0, 1, 3), h=float(rng.uniform(0, 1)), xi=float(rng.uniform(-0.9, 0.9)), theta_bar_deg=tb,
              temperature_k=300.0)
    if s is not None:
        kw["s"] = s
    bands = BandSet.gaussian([0.5, 1.6, 9.0], [0.05, 0.1, 0.5])
    il = BandIllumination(direct=np.array([1500.0, 250.0, 0.0]), sky=np.array([180.0, 20.0, 0.0]), source="t")
    p = HapkeParams(**kw)
    tables = {3: bk.sky_table(p, hf, n_mu=8, n_psi=8)}          # a coarse rule: this test is about edges
    L = bk.band_radiance({3: p}, np.full(n, 3), vecs[0], vecs[1, 0] + [0, 0, 1e-3], vecs[2],
                         np.full(n, vis), np.full(n, svf), bands, il, h_function=hf, sky_tables=tables)
    assert np.all(np.isfinite(L)) and np.all(L >= 0)


def _mixed_args(rng, mats, codes, bands):
    """band_radiance's positional arguments for `codes` (random directions, sun visibility, sky
    view and illumination) and coarse sky tables of `mats`."""
    n, nb = codes.size, len(bands)
    normal, to_sun, to_view = _scene(rng, n)
    vis, svf = rng.uniform(0, 1, n), rng.uniform(0.2, 1, n)
    il = BandIllumination(direct=rng.uniform(100, 1800, nb), sky=rng.uniform(5, 300, nb), source="test")
    tables = {c: bk.sky_table(p, n_mu=8, n_psi=8) for c, p in mats.items()}
    return (mats, codes, normal, to_sun, to_view, vis, svf, bands, il), tables


@pytest.mark.parametrize("k", [1, 4])
def test_mixed_material_blocks_equal_the_per_material_path(monkeypatch, k):
    """Blocks that mix materials (bandkernel._stacked_rows: stacked tables, one gather per step)
    give the per-material path's radiance bit for bit: smooth and rough, thermal and not, uniform
    specular, background samples inside pixels, pixel averaging, float32 output."""
    rng = np.random.default_rng(31)
    n = 4 * 150
    bands = BandSet.gaussian([0.45, 0.55, 0.65, 1.6, 9.5], [0.06, 0.06, 0.06, 0.1, 0.5])
    nb = len(bands)
    mats = {3: HapkeParams(w=rng.uniform(0.1, 0.9, nb), h=0.06, xi=-0.2),
            5: HapkeParams(w=rng.uniform(0.1, 0.9, nb), h=0.03, xi=0.25, theta_bar_deg=25.0, temperature_k=310.0),
            8: HapkeParams(w=rng.uniform(0.1, 0.9, nb), h=0.0, xi=-0.4, s=4.0, temperature_k=290.0),
            9: HapkeParams(w=rng.uniform(0.1, 0.9, nb), b0=rng.uniform(0.2, 1.0, nb), h=0.1, xi=0.1, theta_bar_deg=10.0)}
    codes = rng.choice([-1, 3, 5, 8, 9], n, p=[0.1, 0.3, 0.2, 0.2, 0.2])
    codes[:40] = 3                                          # a run of one material (broadcast blocks)
    args, tables = _mixed_args(rng, mats, codes, bands)
    kw = dict(samples_per_pixel=k, sky_tables=tables)
    assert all(bk._stackable(bk._material(p, "exact")) for p in mats.values())
    stacked = bk.band_radiance(*args, blocking=bk.Blocking(chunk_samples=64, block_rows=16), **kw)
    stacked32 = bk.band_radiance(*args, out_dtype=np.float32, blocking=bk.Blocking(threads=2, block_rows=16), **kw)
    monkeypatch.setattr(bk, "_stackable", lambda mat: False)
    per_material = bk.band_radiance(*args, blocking=bk.Blocking(chunk_samples=64, block_rows=16), **kw)
    per_material32 = bk.band_radiance(*args, out_dtype=np.float32, blocking=bk.Blocking(threads=2, block_rows=16), **kw)
    assert np.array_equal(stacked, per_material)
    assert np.array_equal(stacked32, per_material32) and stacked32.dtype == np.float32
    assert np.all(np.isfinite(stacked)) and np.all(stacked >= 0) and np.any(stacked > 0)


def test_materials_that_cannot_be_stacked_use_the_per_material_path():
    """A per-band phase function (or a non-exact H) is evaluated one material at a time, and gives
    the same radiance as evaluated alone."""
    rng = np.random.default_rng(32)
    n = 80
    bands = BandSet.gaussian([0.45, 0.55, 0.65], [0.06, 0.06, 0.06])
    mats = {1: HapkeParams(w=[0.2, 0.4, 0.6], h=0.06, xi=[-0.3, 0.0, 0.2]),
            2: HapkeParams(w=[0.5, 0.5, 0.7], h=0.02, xi=0.1)}
    assert not bk._stackable(bk._material(mats[1], "exact")) and bk._stackable(bk._material(mats[2], "exact"))
    assert not bk._stackable(bk._material(mats[2], "hapke2002"))
    codes = rng.choice([1, 2], n)
    normal, to_sun, to_view = _scene(rng, n)
    il = BandIllumination(direct=np.array([1500.0, 1600.0, 1400.0]), sky=np.array([200.0, 150.0, 100.0]), source="t")
    both = bk.band_radiance(mats, codes, normal, to_sun, to_view, None, None, bands, il)
    for c in (1, 2):
        alone = bk.band_radiance({c: mats[c]}, np.where(codes == c, c, -1), normal, to_sun, to_view, None, None,
                                 bands, il)
        assert np.array_equal(both[codes == c], alone[codes == c])


@pytest.mark.parametrize("kw", [dict(h=0.05, xi=-0.2), dict(h=0.0, xi=0.3, s=4.0),
                                dict(h=0.1, b0=[0.3, 0.9, 1.0], xi=-0.5, s=6.0, n=[1.3, 1.6, 2.5]),
                                dict(h=0.02, phase="dhg", b=0.4, c=0.3)])
@pytest.mark.parametrize("h_function", H_METHODS)
def test_r_hd_of_a_smooth_surface_by_the_factorised_sum(kw, h_function):
    """Smooth surfaces with one phase function: r_hd from the factorised sum over the rule (H(mu0)
    at its incidence cosines only) equals the direction-by-direction sum and
    hapke.hemispherical_directional_r to rounding, w from 0 to 1 included."""
    p = HapkeParams(w=[0.0, 0.6, 1.0], **kw)
    mat = bk._material(p, h_function)
    assert mat.theta_bar <= 0 and mat.phase_uniform
    mu = np.array([1e-12, 0.01, 0.3, 0.7, 1.0])
    got = bk._hemi_r_hd(p, mu, h_function, 24, 24)
    ref = hapke.hemispherical_directional_r(p, mu, h_function=h_function, n_mu=24, n_psi=24)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    if p.s is None:
        assert np.all(got[:, 0] == 0.0)            # w = 0: nothing scattered


def test_band_radiance_float32_precision_within_the_stated_bound():
    """precision="float32": within PRECISION_FLOAT32_RTOL of each sample's largest band of the
    float64 result (smooth and rough, thermal, specular, background, pixel averaging), the same
    bits whatever the chunks and threads, and a bad value names the field."""
    rng = np.random.default_rng(33)
    n = 4 * 200
    bands = BandSet.gaussian([0.45, 0.55, 0.65, 1.6, 9.5], [0.06, 0.06, 0.06, 0.1, 0.5])
    nb = len(bands)
    mats = {3: HapkeParams(w=rng.uniform(0.01, 0.99, nb), h=0.06, xi=-0.2),
            5: HapkeParams(w=rng.uniform(0.01, 0.99, nb), h=0.03, xi=0.25, theta_bar_deg=25.0, temperature_k=310.0),
            8: HapkeParams(w=np.array([1e-6, 0.3, 0.999999, 0.5, 0.2]), h=0.0, xi=-0.4, s=4.0, temperature_k=290.0)}
    codes = rng.choice([-1, 3, 5, 8], n)
    args, tables = _mixed_args(rng, mats, codes, bands)
    for k in (1, 4):
        ref = bk.band_radiance(*args, samples_per_pixel=k, sky_tables=tables)
        f32 = bk.band_radiance(*args, samples_per_pixel=k, sky_tables=tables,
                               blocking=bk.Blocking(arithmetic="float32"))
        f32b = bk.band_radiance(*args, samples_per_pixel=k, sky_tables=tables,
                                blocking=bk.Blocking(arithmetic="float32", chunk_samples=40, threads=2, block_rows=8))
        assert np.array_equal(f32, f32b)
        scale = np.max(np.abs(ref), axis=-1, keepdims=True)
        rel = np.abs(f32 - ref) / np.where(scale > 0, scale, 1.0)
        assert np.all(np.isfinite(f32)) and np.all(f32 >= 0)
        assert rel.max() <= bk.PRECISION_FLOAT32_RTOL, rel.max()
        assert rel.max() > 0                                  # float32 arithmetic did run
    with pytest.raises(SSMCInputError) as exc:
        bk.band_radiance(*args, blocking=bk.Blocking(arithmetic="float16"))
    assert exc.value.field == "blocking.arithmetic"

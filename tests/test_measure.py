"""Estimators against analytic Gaussians: adaptive moments, wmom, Gaussian fit, S/N, flags.

Every expectation is computed here from the Gaussian parameters (or by galsim), never
from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mcalflow import flags as F
from mcalflow.measure import admom, fit_gauss, render_gauss, wmom
from mcalflow.measure.model import model_flux_s2n

SCALE = 0.263
#: the galsim/ngmix layout for a plain pixel scale: u along columns, v along rows
J_PLAIN = np.array([[0.0, SCALE], [SCALE, 0.0]])


def _rotated_sheared_jacobian(angle_deg=30.0, shear=(0.03, -0.02)):
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    g1, g2 = shear
    sh = np.array([[1 + g1, g2], [g2, 1 - g1]]) / math.sqrt(1 - g1 * g1 - g2 * g2)
    return SCALE * rot @ sh @ np.array([[0.0, 1.0], [1.0, 0.0]])


J_ROT = _rotated_sheared_jacobian()


def cov_from(T, e1, e2):
    """World covariance [[Cuu, Cuv], [Cuv, Cvv]] of a Gaussian with T and distortion e."""
    return 0.5 * T * np.array([[1 + e1, e2], [e2, 1 - e1]])


def cov_from_g(T, g1, g2):
    gg = g1 * g1 + g2 * g2
    return cov_from(T, 2 * g1 / (1 + gg), 2 * g2 / (1 + gg))


def draw(shape, jac, row, col, cov, flux=1.0):
    """Analytic pixel-centre Gaussian: flux |det J| / (2 pi sqrt det C) exp(-chi2 / 2)."""
    r, c = np.mgrid[: shape[0], : shape[1]].astype(float)
    u = jac[0, 0] * (r - row) + jac[0, 1] * (c - col)
    v = jac[1, 0] * (r - row) + jac[1, 1] * (c - col)
    P = np.linalg.inv(cov)
    chi2 = P[0, 0] * u * u + 2 * P[0, 1] * u * v + P[1, 1] * v * v
    norm = flux * abs(np.linalg.det(jac)) / (2 * math.pi * math.sqrt(np.linalg.det(cov)))
    return norm * np.exp(-0.5 * chi2)


def pixel_shift(jac, du, dv):
    """Pixel offset (dr, dc) of a world offset."""
    return np.linalg.solve(jac, [du, dv])


CASES = [  # T (arcsec^2), e1, e2, world offset du, dv (arcsec)
    (0.35, 0.0, 0.0, 0.0, 0.0),
    (0.5, 0.2, -0.1, 0.1, -0.2),
    (0.8, -0.3, 0.25, -0.3, 0.15),
    (1.2, 0.05, 0.4, 0.05, 0.3),
]


def _batch(jac, shape=(64, 64), flux=10.0):
    ims, rows, cols, covs = [], [], [], []
    row0, col0 = (shape[0] - 1) / 2.0, (shape[1] - 1) / 2.0
    for T, e1, e2, du, dv in CASES:
        dr, dc = pixel_shift(jac, du, dv)
        cov = cov_from(T, e1, e2)
        ims.append(draw(shape, jac, row0 + dr, col0 + dc, cov, flux))
        rows.append(row0 + dr)
        cols.append(col0 + dc)
        covs.append(cov)
    n = len(CASES)
    return (np.array(ims), np.full(n, row0), np.full(n, col0), np.array(rows),
            np.array(cols), np.array(covs))


@pytest.mark.parametrize("jac", [J_PLAIN, J_ROT], ids=["plain", "rot30_sheared"])
@pytest.mark.parametrize("accelerate", [True, False])
def test_admom_recovers_gaussians(jac, accelerate):
    ims, row0, col0, rows, cols, covs = _batch(jac)
    n = len(ims)
    res = admom(ims, np.ones_like(ims), np.repeat(jac[None], n, 0), row0, col0,
                accelerate=accelerate)
    assert np.all(res["flags"] == 0)
    for i, (T, e1, e2, _, _) in enumerate(CASES):
        assert res["T"][i] == pytest.approx(T, rel=1e-6)
        assert abs(res["e1"][i] - e1) < 1e-6
        assert abs(res["e2"][i] - e2) < 1e-6
        assert abs(res["Icc"][i] - covs[i][0, 0]) < 1e-6 * T
        assert abs(res["Irc"][i] - covs[i][0, 1]) < 1e-6 * T
        assert abs(res["Irr"][i] - covs[i][1, 1]) < 1e-6 * T
    np.testing.assert_allclose(res["row"], rows, atol=1e-6, rtol=0)
    np.testing.assert_allclose(res["col"], cols, atol=1e-6, rtol=0)
    np.testing.assert_allclose(res["flux"], 10.0, rtol=1e-6)


def test_admom_independent_of_guess_and_masked_pixels():
    ims, row0, col0, _, _, _ = _batch(J_ROT)
    w = np.ones_like(ims)
    ref = admom(ims, w, J_ROT, row0, col0)
    other = admom(ims, w, J_ROT, row0 + 1.0, col0 - 1.0, T_guess=2.0)
    for key in ("T", "e1", "e2", "row", "col"):
        np.testing.assert_allclose(other[key], ref[key], rtol=1e-7, atol=1e-7)
    # pixels with zero weight are ignored whatever their value
    w[:, 30:33, 25:28] = 0.0
    masked = admom(ims, w, J_ROT, row0, col0)
    ims[:, 30:33, 25:28] = 1e6
    garbage = admom(ims, w, J_ROT, row0, col0)
    assert np.all(masked["flags"] == 0)
    for key in ("T", "e1", "e2", "row", "col", "flux", "s2n"):
        np.testing.assert_array_equal(garbage[key], masked[key])


def test_admom_cen_shift():
    shape = (48, 48)
    im = draw(shape, J_PLAIN, 30.0, 30.0, cov_from(0.4, 0.0, 0.0))[None]
    res = admom(im, np.ones_like(im), J_PLAIN, [20.0], [20.0], max_shift=0.5)
    assert res["flags"][0] & F.CEN_SHIFT
    assert np.isnan(res["e1"][0]) and np.isfinite(res["row"][0])


def _weighted_expectation(cov, delta, fwhm):
    """Moments about the weight centre of a Gaussian (cov, offset delta) times W."""
    sig2 = (fwhm / (2 * math.sqrt(2 * math.log(2)))) ** 2
    W = sig2 * np.eye(2)
    Cp = np.linalg.inv(np.linalg.inv(cov) + np.linalg.inv(W))
    mu = Cp @ np.linalg.solve(cov, delta)
    return Cp + np.outer(mu, mu), W


@pytest.mark.parametrize("jac", [J_PLAIN, J_ROT], ids=["plain", "rot30_sheared"])
def test_wmom_matches_analytic_weighted_moments(jac):
    shape = (64, 64)
    row0 = col0 = 31.5
    fwhm = 1.2
    wval = 4.0
    flux = 25.0
    for T, e1, e2, du, dv in CASES:
        cov = cov_from(T, e1, e2)
        dr, dc = pixel_shift(jac, du, dv)
        im = draw(shape, jac, row0 + dr, col0 + dc, cov, flux)[None]
        res = wmom(im, np.full_like(im, wval), jac, [row0], [col0], fwhm=fwhm)
        assert res["flags"][0] == 0
        M, W = _weighted_expectation(cov, np.array([du, dv]), fwhm)
        Texp = M[0, 0] + M[1, 1]
        assert res["T"][0] == pytest.approx(Texp, rel=1e-8)
        assert res["e1"][0] == pytest.approx((M[0, 0] - M[1, 1]) / Texp, abs=1e-8)
        assert res["e2"][0] == pytest.approx(2 * M[0, 1] / Texp, abs=1e-8)
        assert res["Icc"][0] == pytest.approx(M[0, 0], rel=1e-8)
        assert res["Irr"][0] == pytest.approx(M[1, 1], rel=1e-8)
        # least-squares amplitude of the weight-function model, from the Gaussian integrals
        CW = cov + W
        d = np.array([du, dv])
        overlap = math.exp(-0.5 * d @ np.linalg.solve(CW, d)) / (
            2 * math.pi * math.sqrt(np.linalg.det(CW)))
        detj = abs(np.linalg.det(jac))
        s_mm = detj / (4 * math.pi * math.sqrt(np.linalg.det(W)))
        s_im = flux * detj * overlap
        assert res["flux"][0] == pytest.approx(s_im / s_mm, rel=1e-8)
        assert res["s2n"][0] == pytest.approx(math.sqrt(wval) * s_im / math.sqrt(s_mm), rel=1e-8)
        assert res["row"][0] == row0 and res["col"][0] == col0


GAUSS_CASES = [  # T_gal, g1, g2, kernel (Irr, Irc, Icc), offset du, dv
    (0.3, 0.2, -0.1, (0.25, 0.02, 0.3), (0.08, -0.18)),
    (0.6, -0.35, 0.3, (0.2, 0.0, 0.2), (0.0, 0.0)),
    (0.1, 0.05, 0.15, (0.35, -0.05, 0.3), (-0.2, 0.1)),
    (1.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.1, 0.1)),
]


@pytest.mark.parametrize("jac", [J_PLAIN, J_ROT], ids=["plain", "rot30_sheared"])
def test_gauss_fit_recovers_prekernel_gaussian(jac):
    shape = (64, 64)
    row0 = col0 = 31.5
    flux = 100.0
    ims, rows, cols, K = [], [], [], []
    for T, g1, g2, (kIrr, kIrc, kIcc), (du, dv) in GAUSS_CASES:
        total = cov_from_g(T, g1, g2) + np.array([[kIcc, kIrc], [kIrc, kIrr]])
        dr, dc = pixel_shift(jac, du, dv)
        ims.append(draw(shape, jac, row0 + dr, col0 + dc, total, flux))
        rows.append(row0 + dr)
        cols.append(col0 + dc)
        K.append((kIrr, kIrc, kIcc))
    ims = np.array(ims)
    K = np.array(K)
    n = len(ims)
    # huge weight: noiseless and S/N ~ 1e6, so the weak priors are negligible
    res = fit_gauss(ims, np.full_like(ims, 1e10), jac, np.full(n, row0), np.full(n, col0),
                    K[:, 0], K[:, 1], K[:, 2])
    assert np.all(res["flags"] == 0), [F.flagstr(f) for f in res["flags"]]
    for i, (T, g1, g2, _, _) in enumerate(GAUSS_CASES):
        assert abs(res["e1"][i] - g1) < 1e-6
        assert abs(res["e2"][i] - g2) < 1e-6
        assert res["T"][i] == pytest.approx(T, rel=1e-6)
        cov = cov_from_g(T, g1, g2)
        assert res["Icc"][i] == pytest.approx(cov[0, 0], rel=1e-6, abs=1e-9)
        assert res["Irc"][i] == pytest.approx(cov[0, 1], rel=1e-6, abs=1e-9)
        assert res["Irr"][i] == pytest.approx(cov[1, 1], rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(res["flux"], flux, rtol=1e-6)
    np.testing.assert_allclose(res["row"], rows, atol=1e-6, rtol=0)
    np.testing.assert_allclose(res["col"], cols, atol=1e-6, rtol=0)


def test_gauss_fit_noise_is_unbiased_and_converges():
    # at S/N ~ 275 the fit converges; the mean g over noise realisations stays near truth
    rng = np.random.default_rng(42)
    shape = (48, 48)
    n = 200
    T, g1, g2 = 0.5, 0.15, -0.1
    K = np.array([[0.2, 0.01], [0.01, 0.22]])  # [[Icc, Irc], [Irc, Irr]]
    im0 = draw(shape, J_PLAIN, 23.5, 23.5, cov_from_g(T, g1, g2) + K, 50.0)
    sigma = 0.02
    ims = im0[None] + rng.normal(scale=sigma, size=(n,) + shape)
    res = fit_gauss(ims, np.full_like(ims, sigma**-2), J_PLAIN, 23.5, 23.5,
                    K[1, 1], K[0, 1], K[0, 0])
    ok = res["flags"] == 0
    assert ok.mean() > 0.98
    expected = math.sqrt(np.sum(im0**2)) / sigma  # sqrt(sum w m^2) of the true model
    assert np.median(res["s2n"][ok]) == pytest.approx(expected, rel=0.05)
    err = res["e1"][ok].std() / math.sqrt(ok.sum())
    assert abs(res["e1"][ok].mean() - g1) < 5 * err + 0.01
    assert abs(res["e2"][ok].mean() - g2) < 5 * err + 0.01


def test_s2n_equals_analytic_for_known_amplitude():
    shape = (48, 48)
    wval = 2.5
    cov = cov_from(0.45, 0.1, -0.2)
    im = draw(shape, J_ROT, 23.2, 24.1, cov, flux=30.0)[None]
    w = np.full_like(im, wval)
    expected = math.sqrt(np.sum(wval * im**2))  # sqrt(sum w m^2), m the true model
    am = admom(im, w, J_ROT, [23.5], [23.5])
    assert am["s2n"][0] == pytest.approx(expected, rel=1e-6)
    assert am["flux"][0] == pytest.approx(30.0, rel=1e-6)
    g = fit_gauss(im, w * 1e8, J_ROT, [23.5], [23.5], [0.0], [0.0], [0.0])
    assert g["s2n"][0] / 1e4 == pytest.approx(expected, rel=1e-6)
    # the shared fit directly
    flux, s2n = model_flux_s2n(im, w, J_ROT, [23.2], [24.1], [cov[1, 1]], [cov[0, 1]],
                               [cov[0, 0]])
    assert flux[0] == pytest.approx(30.0, rel=1e-10)
    assert s2n[0] == pytest.approx(expected, rel=1e-10)


@pytest.mark.parametrize("jac, e1, e2", [(J_ROT, 0.3, -0.2), (J_PLAIN, 0.0, 0.956)])
def test_flux_and_s2n_sums_equal_brute_force_over_the_ellipse(jac, e1, e2):
    # both ways of summing: the box recurrences, and one exp per pixel for a weight so
    # elongated (axis ratio 0.15 at 45 degrees to the pixels) that the box would overflow
    from mcalflow.measure.model_nb import CHI2_MAX, MAX_BOX_CROSS, pixel_metric

    shape, row, col = (45, 47), 21.7, 23.4
    cov = cov_from(0.9, e1, e2)
    rng = np.random.default_rng(3)
    im = draw(shape, jac, row, col, cov, flux=30.0) + rng.normal(0, 0.01, shape)
    w = rng.uniform(0.5, 2.0, shape)
    w[rng.random(shape) < 0.1] = 0.0
    w[20, 20] = 0.0
    im[20, 20] = np.nan  # masked: must not reach the sums
    q00, q01, q11, _ = pixel_metric(jac, cov[0, 0], cov[0, 1], cov[1, 1])
    rho = abs(q01) / math.sqrt(q00 * q11)
    assert (CHI2_MAX * rho / (1 - rho * rho) >= MAX_BOX_CROSS) == (e2 > 0.9)
    m1 = draw(shape, jac, row, col, cov)
    r, c = np.mgrid[: shape[0], : shape[1]].astype(float)
    chi2 = q00 * (r - row) ** 2 + 2 * q01 * (r - row) * (c - col) + q11 * (c - col) ** 2
    use = (chi2 < CHI2_MAX) & (w > 0)
    s_im = np.sum((w * im * m1)[use])
    s_mm = np.sum((w * m1 * m1)[use])
    flux, s2n = model_flux_s2n(im[None], w[None], jac, [row], [col], [cov[1, 1]],
                               [cov[0, 1]], [cov[0, 0]])  # Irr = Cvv, Irc, Icc = Cuu
    assert flux[0] == pytest.approx(s_im / s_mm, rel=1e-12)
    assert s2n[0] == pytest.approx(s_im / math.sqrt(s_mm), rel=1e-12)


def test_render_gauss_matches_analytic():
    shape = (40, 44)
    cov = cov_from(0.6, -0.2, 0.3)
    out = render_gauss(shape, J_ROT[None], [19.3], [22.8], [cov[1, 1]], [cov[0, 1]],
                       [cov[0, 0]], [7.0])
    np.testing.assert_allclose(out[0], draw(shape, J_ROT, 19.3, 22.8, cov, 7.0),
                               rtol=0, atol=1e-12)
    bad = render_gauss(shape, J_ROT, [np.nan], [1.0], [0.1], [0.0], [0.1], [1.0])
    assert np.all(bad == 0)


def _flag_batch():
    shape = (32, 32)
    good = draw(shape, J_PLAIN, 15.5, 15.5, cov_from(0.4, 0.1, 0.0), 10.0)
    ims = np.array([good, good, np.zeros(shape), -good, good])
    w = np.ones_like(ims)
    w[1] = 0.0
    ims[4, 15, 15] = np.nan
    return ims, w


@pytest.mark.parametrize("name", ["am", "wmom", "gauss"])
def test_flags_never_raise(name):
    ims, w = _flag_batch()
    n = len(ims)
    r0 = np.full(n, 15.5)
    if name == "am":
        res = admom(ims, w, J_PLAIN, r0, r0)
    elif name == "wmom":
        res = wmom(ims, w, J_PLAIN, r0, r0)
    else:
        res = fit_gauss(ims, w, J_PLAIN, r0, r0, np.full(n, 0.1), np.zeros(n), np.full(n, 0.1))
    assert set(res) == {"flags", "e1", "e2", "T", "flux", "s2n", "row", "col", "Irr", "Irc",
                        "Icc"}
    for key, arr in res.items():
        assert arr.shape == (n,)
        assert arr.dtype == (np.int64 if key == "flags" else np.float64)
    flags = res["flags"]
    assert flags[0] == 0
    assert flags[1] == F.NO_GOOD_PIXELS
    assert flags[2] & F.NONPOS_FLUX
    assert flags[3] & F.NONPOS_FLUX
    assert flags[4] != 0  # NaN pixel: a flagged row, not a NaN-valued good row
    for key in ("e1", "e2", "T", "flux", "s2n", "Irr", "Irc", "Icc"):
        assert np.all(np.isfinite(res[key][flags == 0]))
        assert np.all(np.isnan(res[key][flags != 0]))
    assert np.all(np.isfinite(res["row"])) and np.all(np.isfinite(res["col"]))


def test_empty_batch():
    z = np.zeros((0, 8, 8))
    for res in (admom(z, z, np.zeros((0, 2, 2)), [], []), wmom(z, z, J_PLAIN, [], [])):
        assert all(len(v) == 0 for v in res.values())


galsim = pytest.importorskip("galsim")


def _galsim_jacobian(wcs):
    # [[dudrow, dudcol], [dvdrow, dvdcol]] with row = y, col = x
    return np.array([[wcs.dudy, wcs.dudx], [wcs.dvdy, wcs.dvdx]])


@pytest.mark.parametrize("g", [(0.1, -0.05), (-0.2, 0.3)])
def test_sheared_by_galsim(g):
    wcs = galsim.JacobianWCS(0.25, 0.04, -0.03, 0.27)
    jac = _galsim_jacobian(wcs)
    sigma = 0.55
    shift = (0.12, -0.07)
    obj = galsim.Gaussian(sigma=sigma, flux=12.0).shear(g1=g[0], g2=g[1]).shift(*shift)
    im = obj.drawImage(nx=64, ny=64, wcs=wcs, method="no_pixel").array[None]
    row0 = col0 = 31.5  # galsim's true centre of an even stamp, zero-based
    shear = galsim.Shear(g1=g[0], g2=g[1])
    res = admom(im, np.ones_like(im), jac, [row0], [col0])
    assert res["flags"][0] == 0
    assert res["e1"][0] == pytest.approx(shear.e1, abs=1e-6)
    assert res["e2"][0] == pytest.approx(shear.e2, abs=1e-6)
    # galsim shears preserve area: det C = sigma^4
    assert res["T"][0] == pytest.approx(2 * sigma**2 / math.sqrt(1 - shear.e**2), rel=1e-6)
    dr, dc = pixel_shift(jac, *shift)
    assert res["row"][0] == pytest.approx(row0 + dr, abs=1e-6)
    assert res["col"][0] == pytest.approx(col0 + dc, abs=1e-6)
    assert res["flux"][0] == pytest.approx(12.0, rel=1e-6)

    # the Gaussian fit, with a galsim Gaussian PSF as kernel, returns the reduced shear
    psf_sigma = 0.4
    # tight gsparams: the convolution is drawn by FFT, whose default accuracy is ~1e-5
    gsp = galsim.GSParams(kvalue_accuracy=1e-12, maxk_threshold=1e-12, folding_threshold=1e-8)
    conv = galsim.Convolve(obj, galsim.Gaussian(sigma=psf_sigma), gsparams=gsp)
    imc = conv.drawImage(nx=64, ny=64, wcs=wcs, method="no_pixel").array[None]
    k = psf_sigma**2
    fit = fit_gauss(imc, np.full_like(imc, 1e10), jac, [row0], [col0], [k], [0.0], [k])
    assert fit["flags"][0] == 0
    assert fit["e1"][0] == pytest.approx(g[0], abs=1e-6)
    assert fit["e2"][0] == pytest.approx(g[1], abs=1e-6)
    assert fit["T"][0] == pytest.approx(2 * sigma**2 / math.sqrt(1 - shear.e**2), rel=1e-6)


def _noisy_exponentials(n=40, seed=3):
    """Exponential discs convolved with a Moffat PSF, S/N ~ 20-100, and the PSF moments."""
    rng = np.random.default_rng(seed)
    psf = galsim.Moffat(beta=2.5, fwhm=0.9)
    ims = []
    for _ in range(n):
        gal = galsim.Exponential(half_light_radius=rng.uniform(0.3, 0.8), flux=1.0)
        gal = gal.shear(g1=rng.uniform(-0.3, 0.3), g2=rng.uniform(-0.3, 0.3))
        obj = galsim.Convolve(gal, psf).shift(*rng.uniform(-0.2, 0.2, 2))
        ims.append(obj.drawImage(nx=48, ny=48, scale=SCALE).array * rng.uniform(150, 600))
    ims = np.array(ims) + rng.normal(size=(n, 48, 48))
    pim = psf.drawImage(nx=48, ny=48, scale=SCALE).array[None]
    pm = admom(pim, np.ones_like(pim), J_PLAIN, [23.5], [23.5])
    assert pm["flags"][0] == 0
    return ims, (pm["Irr"][0], pm["Irc"][0], pm["Icc"][0])


def test_converged_results_do_not_depend_on_the_start():
    # metacal differences shapes at the 1e-2 level and needs them to ~1e-5: the fixed
    # point / optimum must be reached, not approximately approached from the start
    ims, K = _noisy_exponentials()
    n = len(ims)
    w = np.ones_like(ims)
    r0 = np.full(n, 23.5)
    a = admom(ims, w, J_PLAIN, r0, r0)
    b = admom(ims, w, J_PLAIN, r0 + 0.6, r0 - 0.4, T_guess=1.5, accelerate=False)
    ok = (a["flags"] == 0) & (b["flags"] == 0)
    assert ok.mean() > 0.95
    for key in ("e1", "e2", "T", "row", "col"):
        np.testing.assert_allclose(a[key][ok], b[key][ok], rtol=1e-7, atol=1e-7)

    g = fit_gauss(ims, w, J_PLAIN, r0, r0, *K)
    guess = np.stack([g["row"] + 0.3, g["col"] - 0.2, 0.5 * g["e1"], -0.5 * g["e2"],
                      1.3 * g["T"] + 0.05, 0.8 * g["flux"]], axis=1)
    h = fit_gauss(ims, w, J_PLAIN, r0, r0, *K, guess=guess)
    ok = (g["flags"] == 0) & (h["flags"] == 0)
    assert ok.mean() > 0.95
    for key in ("e1", "e2", "T", "row", "col", "flux"):
        np.testing.assert_allclose(g[key][ok], h[key][ok], rtol=1e-9, atol=1e-9)


def test_admom_warm_start_same_fixed_point_fewer_iterations():
    # admom's start option: the same objects sheared by 1% (same noise), started from
    # the unsheared objects' moments, reach the cold start's moments in fewer iterations
    # (metacal does not use it: see test_each_metacal_type_is_measured_from_its_own_image_alone)
    rng = np.random.default_rng(11)
    psf = galsim.Moffat(beta=2.5, fwhm=0.9)
    n = 12
    base, sheared = [], []
    for _ in range(n):
        gal = galsim.Exponential(half_light_radius=rng.uniform(0.3, 0.8), flux=1.0)
        gal = gal.shear(g1=rng.uniform(-0.3, 0.3), g2=rng.uniform(-0.3, 0.3))
        amp = rng.uniform(150, 600)
        noise = rng.normal(size=(48, 48))
        for out, g in ((base, 0.0), (sheared, 0.01)):
            obj = galsim.Convolve(gal.shear(g1=g, g2=-g), psf)
            out.append(obj.drawImage(nx=48, ny=48, scale=SCALE).array * amp + noise)
    base, sheared = np.array(base), np.array(sheared)
    w = np.ones_like(base)
    r0 = np.full(n, 23.5)
    start = admom(base, w, J_PLAIN, r0, r0)
    cold = admom(sheared, w, J_PLAIN, r0, r0, return_niter=True)
    warm = admom(sheared, w, J_PLAIN, r0, r0, start=start, return_niter=True)
    assert np.all(cold["flags"] == 0) and np.all(warm["flags"] == 0)
    for key in ("e1", "e2", "T", "row", "col", "flux", "s2n"):
        np.testing.assert_allclose(warm[key], cold[key], rtol=1e-8, atol=1e-8)
    assert warm["niter"].mean() < cold["niter"].mean() - 1.5
    assert np.all(warm["niter"] <= cold["niter"])

    # started at its own fixed point, it stays there
    again = admom(sheared, w, J_PLAIN, r0, r0, start=cold, return_niter=True)
    assert np.all(again["niter"] <= 2)
    np.testing.assert_allclose(again["e1"], cold["e1"], rtol=0, atol=1e-9)
    # no usable start (flagged, NaN, not positive definite, beyond max_shift): the round
    # guess, bit for bit
    bad = {k: np.array(v, dtype=float) for k, v in start.items() if k != "flags"}
    bad["flags"] = np.zeros(n, dtype=np.int64)
    bad["flags"][0] = F.MAXIT
    bad["Irr"][1] = np.nan
    bad["Irc"][2] = 2.0 * bad["Icc"][2]
    bad["row"][3] += 30.0
    mixed = admom(sheared, w, J_PLAIN, r0, r0, start=bad, return_niter=True)
    for key in cold:
        np.testing.assert_array_equal(mixed[key][:4], cold[key][:4])
    np.testing.assert_array_equal(mixed["niter"][4:], warm["niter"][4:])


def test_gauss_fit_of_a_point_source():
    # a star is the kernel itself: T scatters around 0 and T <= 0 is flagged, not raised
    K = np.array([[0.2, 0.01], [0.01, 0.22]])  # [[Icc, Irc], [Irc, Irr]]
    rng = np.random.default_rng(5)
    sigma = 0.05
    ims = draw((48, 48), J_PLAIN, 23.5, 23.5, K, 100.0)[None] + rng.normal(
        scale=sigma, size=(30, 48, 48))
    res = fit_gauss(ims, np.full_like(ims, sigma**-2), J_PLAIN, 23.5, 23.5, K[1, 1], K[0, 1],
                    K[0, 0])
    assert set(np.unique(res["flags"])) <= {0, F.NONPOS_SIZE}
    ok = res["flags"] == 0
    assert ok.any() and np.all(res["T"][ok] < 0.05 * (K[0, 0] + K[1, 1]))
    np.testing.assert_allclose(res["flux"][ok], 100.0, rtol=0.02)


@pytest.mark.parametrize("e", [0.0, 0.5, 0.9, 0.99])
def test_weighted_sums_box_equals_direct_sum(e):
    """The recurrence sums (box, or ellipse rows for e ~ 1) equal a direct exp sum."""
    from mcalflow.measure.am_nb import _weighted_sums
    from mcalflow.measure.model_nb import CHI2_MAX, pixel_metric

    rng = np.random.default_rng(5)
    image = rng.normal(1.0, 1.0, (41, 37))
    weight = np.ones_like(image)
    weight[7, 9] = 0.0  # masked pixels are skipped
    jac = np.array([[0.03, 0.26], [0.25, -0.02]])
    T = 2.0 * 0.7**2
    th = 0.6
    Muu = 0.5 * T * (1 + e * np.cos(2 * th))
    Mvv = 0.5 * T * (1 - e * np.cos(2 * th))
    Muv = 0.5 * T * e * np.sin(2 * th)
    rc, cc = 20.3, 17.6
    got = np.array(_weighted_sums(image, weight, jac, rc, cc, Muu, Muv, Mvv))
    Q00, Q01, Q11, _ = pixel_metric(jac, Muu, Muv, Mvv)
    r, c = np.mgrid[: image.shape[0], : image.shape[1]]
    dr, dc = r - rc, c - cc
    chi2 = Q00 * dr**2 + 2 * Q01 * dr * dc + Q11 * dc**2
    k = np.where((weight > 0) & (chi2 < 2 * CHI2_MAX), image * np.exp(-0.5 * chi2), 0.0)
    u = jac[0, 0] * dr + jac[0, 1] * dc
    v = jac[1, 0] * dr + jac[1, 1] * dc
    want = np.array([k.sum(), (k * u).sum(), (k * v).sum(), (k * u * u).sum(),
                     (k * u * v).sum(), (k * v * v).sum()])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12 * abs(want[0]))


@pytest.mark.parametrize("estimator", ["am", "gauss"])
def test_each_metacal_type_is_measured_from_its_own_image_alone(estimator):
    # the selection response needs every sheared image measured as a real image with
    # that shear would be: a type's result may not depend on which other types were
    # measured with it (a start taken from noshear's result did, at low S/N)
    from mcalflow.config import TYPES, MetacalConfig
    from mcalflow.measurement import measure_types
    from mcalflow.metacal import get_metacal
    from mcalflow.testing import exponential_batch

    batch = exponential_batch(160, (0.02, 0.0), noise=25.0, seed=17, ring=False)
    cfg = MetacalConfig(estimator=estimator)
    mcal = get_metacal(batch, cfg)
    together = measure_types(batch, mcal, cfg)
    s2n = together["noshear"]["s2n"]
    assert np.mean(s2n < 10) > 0.5  # the regime where iterative estimators fail or wander
    for t in TYPES[::-1]:  # alone, and noshear last
        alone = measure_types(batch, mcal, MetacalConfig(estimator=estimator, types=(t,)))
        for key, values in together[t].items():
            np.testing.assert_array_equal(alone[t][key], values, err_msg=f"{t} {key}")
    assert any(np.any(together[t]["flags"] != 0) for t in TYPES)  # failures were compared

"""The Fourier engine against the GalSim reference engine on the same noisy stamps.

Noisy exponential galaxies (S/N ~ 20-50) behind a Moffat PSF (e2 = 0.025) on 0.263"
pixels, fixnoise on; per kernel, for a diagonal and a rotated+sheared WCS and an odd
stamp size. Tolerances (RMS image difference in units of the input noise sigma):

- ``fitgauss``/``gauss``, diagonal WCS: 5e-4. Measured ~1e-4, which is GalSim's own
  error: GalSim with ``pad_factor=8`` moves by the same 1e-4 and lands 2-10x closer to
  this engine (its Quintic k interpolation of a 4x padded stamp is the limit).
- rotated WCS: 3e-3. Measured ~1.8e-3, GalSim's: this engine matches a direct DTFT
  evaluation of the same formula to 1e-5, while GalSim, on a non-axis-aligned WCS,
  zeroes the Gaussian kernel's k image where it falls below ``kvalue_accuracy``
  (1e-5, i.e. |k| > 10.7/arcsec here; not done on axis-aligned grids). Adding that
  cut to the direct evaluation brings it to 4.6e-4 of GalSim.
- ``symmetrize``: 5e-2. The kernel is a barely dilated PSF, so at Nyquist kernel/PSF
  is ~0.5 and the metacal image is dominated by the band edge, where GalSim's result
  depends on its own knobs: ``pad_factor=8`` alone moves it by 2e-2 (checked below).

Responses agree far better than images: median |dR11| < 1e-3 per object (all kernels).
"""

from __future__ import annotations

import galsim
import numpy as np
import pytest

from mcalflow.config import KERNELS, MetacalConfig
from mcalflow.measurement import measure_types
from mcalflow.metacal import get_metacal
from mcalflow.metacal.engine_fourier import metacal_fourier
from mcalflow.metacal.wcs import galsim_wcs
from mcalflow.stamps import StampBatch
from mcalflow.testing import PIXEL_JACOBIAN, PSF, draw_stamp, rotated_jacobian

SIGMA = 0.1
NOBJ = 8
GEOMETRIES = {
    "diagonal48": (PIXEL_JACOBIAN, 48),
    "rotated-wcs48": (rotated_jacobian(), 48),
    "diagonal51": (PIXEL_JACOBIAN, 51),
}
IMAGE_TOL = {"fitgauss": 5e-4, "gauss": 5e-4, "symmetrize": 5e-2}
ROTATED_TOL = 3e-3
_CACHE: dict = {}


def noisy_batch(jacobian=PIXEL_JACOBIAN, stamp=48, n=NOBJ, seed=11) -> StampBatch:
    """Noisy exponentials (S/N ~ 20-50) at random sub-pixel offsets, with a noise field."""
    wcs = galsim_wcs(jacobian)
    psf_img = PSF.drawImage(nx=25, ny=25, wcs=wcs).array
    rng = np.random.default_rng(seed)
    images, row0, col0 = [], [], []
    for _ in range(n):
        gal = galsim.Exponential(half_light_radius=rng.uniform(0.3, 0.7),
                                 flux=rng.uniform(25, 60))
        gal = gal.shear(g1=rng.uniform(-0.2, 0.2), g2=rng.uniform(-0.2, 0.2))
        img, r0, c0 = draw_stamp(galsim.Convolve(gal, PSF), stamp,
                                 rng.uniform(-0.5, 0.5, size=2), wcs=wcs)
        images.append(img + rng.normal(0, SIGMA, img.shape))
        row0.append(r0)
        col0.append(c0)
    images = np.array(images)
    noise = rng.normal(0, SIGMA, images.shape)
    return StampBatch.from_arrays(images, np.full(images.shape, SIGMA**-2), psf_img,
                                  jacobian=jacobian, row0=row0, col0=col0, noise=noise)


def _pair(kernel, geometry):
    key = (kernel, geometry)
    if key not in _CACHE:
        jac, stamp = GEOMETRIES[geometry]
        batch = noisy_batch(jac, stamp)
        out = {}
        for engine in ("galsim", "fourier"):
            cfg = MetacalConfig(kernel=kernel, engine=engine)
            mcal = get_metacal(batch, cfg)
            out[engine] = (mcal, measure_types(batch, mcal, cfg))
        _CACHE[key] = (batch, out)
    return _CACHE[key]


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
@pytest.mark.parametrize("kernel", KERNELS)
def test_images_match_galsim(kernel, geometry):
    _, out = _pair(kernel, geometry)
    g, f = out["galsim"][0], out["fourier"][0]
    np.testing.assert_array_equal(g.flags, f.flags)
    assert np.all(f.flags == 0)
    rms = np.sqrt(np.mean((f.images - g.images) ** 2, axis=(2, 3))) / SIGMA
    tol = IMAGE_TOL[kernel]
    if geometry.startswith("rotated") and kernel != "symmetrize":
        tol = ROTATED_TOL
    assert rms.max() < tol, f"max RMS diff / sigma = {rms.max():.2e} (median {np.median(rms):.2e})"


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
@pytest.mark.parametrize("kernel", KERNELS)
def test_responses_match_galsim(kernel, geometry):
    _, out = _pair(kernel, geometry)
    r11 = {}
    for engine, (_, res) in out.items():
        assert np.all(res["1p"]["flags"] == 0) and np.all(res["1m"]["flags"] == 0)
        r11[engine] = (res["1p"]["e1"] - res["1m"]["e1"]) / 0.02
    d = np.abs(r11["fourier"] - r11["galsim"])
    assert np.median(d) < 1e-3, f"median |dR11| = {np.median(d):.2e}"
    for t in ("noshear", "2p"):
        for q in ("e1", "e2"):
            de = np.abs(out["fourier"][1][t][q] - out["galsim"][1][t][q])
            assert np.median(de) < 2e-4 if kernel != "symmetrize" else np.median(de) < 2e-3


def test_symmetrize_tolerance_is_galsims_own_sensitivity(monkeypatch):
    """GalSim with pad_factor=8 moves symmetrize images as much as the engines differ."""
    batch, out = _pair("symmetrize", "diagonal48")
    base = out["galsim"][0].images
    fourier = out["fourier"][0].images
    original = galsim.InterpolatedImage

    def padded(*args, **kwargs):
        kwargs.setdefault("pad_factor", 8.0)
        return original(*args, **kwargs)

    monkeypatch.setattr(galsim, "InterpolatedImage", padded)
    pad8 = get_metacal(batch.subset(slice(0, 3)), MetacalConfig(kernel="symmetrize")).images
    own = np.median(np.sqrt(np.mean((pad8 - base[:, :3]) ** 2, axis=(2, 3)))) / SIGMA
    ours = np.median(np.sqrt(np.mean((fourier[:, :3] - base[:, :3]) ** 2, axis=(2, 3)))) / SIGMA
    assert own > 0.3 * ours, (own, ours)


@pytest.mark.parametrize("geometry", ["diagonal48", "rotated-wcs48"])
def test_asymmetric_psf_matches_galsim(geometry):
    """A PSF without point symmetry has a complex transform: phases and conjugations
    of the PSF paths (deconvolution, the fixnoise PSF rotated by 90 degrees) show."""
    jac, stamp = GEOMETRIES[geometry]
    batch = noisy_batch(jac, stamp, n=4, seed=21)
    wcs = galsim_wcs(jac)
    lopsided = galsim.Add(PSF.withFlux(0.7),
                          galsim.Gaussian(sigma=0.25, flux=0.3).shift(0.35, 0.15))
    psf = lopsided.drawImage(nx=25, ny=25, wcs=wcs).array
    batch = StampBatch.from_arrays(batch.image, batch.weight, psf / psf.sum(),
                                   jacobian=jac, row0=batch.row0, col0=batch.col0,
                                   noise=batch.noise)
    images = {e: get_metacal(batch, MetacalConfig(engine=e)).images
              for e in ("galsim", "fourier")}
    rms = np.sqrt(np.mean((images["fourier"] - images["galsim"]) ** 2, axis=(2, 3))) / SIGMA
    tol = IMAGE_TOL["fitgauss"] if geometry.startswith("diagonal") else ROTATED_TOL
    assert rms.max() < tol, f"max RMS diff / sigma = {rms.max():.2e}"


def test_flags_equal_on_bad_objects():
    batch = noisy_batch(n=6)
    image = batch.image.copy()
    image[1, 3, 4] = np.nan  # BAD_IMAGE
    psf = np.broadcast_to(batch.psf[0], batch.psf.shape).copy()
    psf[3] = -psf[3]  # BAD_PSF (non-positive sum)
    weight = batch.weight.copy()
    weight[4] = 0.0  # NO_GOOD_PIXELS
    bad = StampBatch.from_arrays(image, weight, psf, jacobian=batch.jacobian, row0=batch.row0,
                                 col0=batch.col0, noise=batch.noise)
    flags = {e: get_metacal(bad, MetacalConfig(engine=e)).flags for e in ("galsim", "fourier")}
    np.testing.assert_array_equal(flags["galsim"], flags["fourier"])
    assert np.count_nonzero(flags["fourier"]) == 3


def test_per_object_failure_never_raises():
    batch = noisy_batch(n=4)
    mcal = get_metacal(batch, MetacalConfig(engine="fourier"))
    image = batch.image.copy()
    image[2, 5, 5] = np.inf
    psf = batch.psf.copy()
    psf[1] = 0.0  # a PSF with no transform to divide by
    out, ok = metacal_fourier(batch.with_arrays(image=image, psf=psf), mcal.kernels,
                              MetacalConfig(engine="fourier", types=("noshear", "1p")),
                              batch.noise)
    np.testing.assert_array_equal(ok, [True, False, False, True])
    assert np.all(out[:, ~ok] == 0)
    np.testing.assert_allclose(out[:, ok], mcal.images[:2, ok], rtol=0, atol=1e-12)


#: a pixel whose -90 degree PSF rotation is exactly [[1, -2], [1, -1]] in pixels: too
#: skewed for the rotated PSF's passes, it takes the second-gather fallback
SKEWED_PJAC = np.array([[-0.1531286, -0.06069524], [-0.21382384, 0.36695243]])


def test_deterministic_and_batch_independent():
    """An object's images are bitwise the same alone, in any batch, in any order."""
    diag = noisy_batch(n=3)
    rot = noisy_batch(jacobian=rotated_jacobian(), n=2, seed=12)
    skew = noisy_batch(jacobian=SKEWED_PJAC[:, ::-1].copy(), n=1, seed=13)
    # mixed geometries: weights reused between neighbours (diag, diag), recomputed at
    # the change (rot); the rotated WCS takes the rotated PSF's passes, the skewed pixel
    # the second-gather fallback (which widens the chunk's grids)
    parts = (diag, rot, skew)
    mixed = StampBatch.from_arrays(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in ("image", "weight", "psf")),
        jacobian=np.concatenate([p.jacobian for p in parts]),
        row0=np.concatenate([p.row0 for p in parts]), col0=np.concatenate([p.col0 for p in parts]),
        noise=np.concatenate([p.noise for p in parts]))
    for kernel in ("fitgauss", "symmetrize"):
        cfg = MetacalConfig(kernel=kernel, engine="fourier")
        a = get_metacal(mixed, cfg).images
        assert np.array_equal(a, get_metacal(mixed, cfg).images)
        for i in range(len(mixed)):
            alone = get_metacal(mixed.subset(slice(i, i + 1)), cfg).images
            assert np.array_equal(alone[:, 0], a[:, i]), (kernel, i)
        order = np.array([4, 1, 5, 0, 3, 2])
        shuffled = get_metacal(mixed.subset(order), cfg).images
        assert np.array_equal(shuffled, a[:, order])


def test_lattice_shortcut_only_for_signed_permutations():
    """The fixnoise lattice identity needs Q^T to map the square output band onto itself:
    an integer Q that is not orthogonal (a strongly skewed pixel) takes the general path."""
    from mcalflow.metacal.engine_fourier import _is_conformal_rotation

    rot = np.array([[[0.0, -1.0], [1.0, 0.0]], [[0.0, 1.0], [-1.0, 0.0]],
                    [[1.0, -2.0], [1.0, -1.0]], [[0.3, -1.0], [1.0, 0.0]]])
    np.testing.assert_array_equal(_is_conformal_rotation(rot), [True, True, False, False])
    batch = noisy_batch(jacobian=SKEWED_PJAC[:, ::-1].copy(), n=2, seed=5)
    mcal = get_metacal(batch, MetacalConfig(engine="fourier"))
    assert np.all(mcal.flags == 0) and np.isfinite(mcal.images).all()


@pytest.mark.parametrize("npad, oy, ox", [(12, 20, 3), (12, 20, 15), (13, 4, 9)])
@pytest.mark.parametrize("has_noise", [True, False])
def test_extended_grid_is_the_full_periodic_plane(npad, oy, ox, has_noise):
    """``_extend``: node (ey, ex) of an object's extended grid holds the full k plane of
    each channel (image, noise, PSF) at ``m = (ex - ox, ey - oy)`` modulo the period, made
    from the rfft2 half planes (the other half by Hermitian symmetry), also when the grid
    spans more than one period; the noise lanes are zero without a noise field."""
    from mcalflow.metacal import engine_fourier_nb as enb

    rng = np.random.default_rng(7)
    planes = rng.normal(size=(3, npad, npad))
    halves = np.fft.rfft2(planes).astype(np.complex64)
    full = np.fft.fft2(planes)
    span = 2 * (oy + ox) + 2
    wrap = np.arange(-span, span + 1) % npad
    grid = np.full((2 * oy + 1, ox + oy + 1, enb.NLANE), np.nan, np.float32)
    enb._extend(halves[0], halves[1], halves[2], has_noise, npad, oy, ox, wrap, span, grid)
    ey, ex = np.meshgrid(np.arange(grid.shape[0]), np.arange(grid.shape[1]), indexing="ij")
    want = full[:, (ey - oy) % npad, (ex - ox) % npad]
    if not has_noise:
        want[1] = 0.0
    got = grid[..., 0:6:2] + 1j * grid[..., 1:6:2].astype(np.complex128)
    np.testing.assert_allclose(np.moveaxis(got, -1, 0), want, rtol=0,
                               atol=1e-5 * np.abs(full).max())
    assert np.isnan(grid[..., 6:]).all()  # lanes 6, 7 are the rotated PSF's: untouched


@pytest.mark.parametrize("angle, g, shape", [
    (30.0, (0.02, 0.0), (25, 25)),     # the lattice part P is the identity or R90 ...
    (100.0, (-0.03, 0.01), (24, 24)),  # ... or any other: every quadrant, even stamps,
    (200.0, (0.01, 0.03), (25, 21)),   # non-square stamps
    (290.0, (0.05, -0.04), (21, 25)),
])
def test_rotated_psf_grid_is_the_dtft_of_the_rotated_psf(angle, g, shape):
    """The off-lattice fixnoise PSF: gathering its grid (built by four 1-d passes) at any
    q gives the exact transform B(Q^T q) of the PSF's pixels, to 1e-5 of B(0), and keeps
    its relative precision where B is small (double-precision transform)."""
    from mcalflow.metacal import engine_fourier as ef
    from mcalflow.metacal import engine_fourier_nb as enb
    from mcalflow.metacal.fixnoise import NOISE_PSF_ROTATION_DEG

    jac = rotated_jacobian(angle_deg=angle, g1=g[0], g2=g[1])
    psf = galsim.Kolmogorov(fwhm=1.1).shear(g1=0.02, g2=-0.01).drawImage(
        nx=shape[1], ny=shape[0], wcs=galsim_wcs(jac), offset=(0.3, -0.2)).array[None]
    pjac = ef._pixel_jacobian(jac[None])
    rot = np.linalg.inv(pjac) @ ef._rotation_matrix(NOISE_PSF_ROTATION_DEG)[None] @ pjac
    assert not ef._is_conformal_rotation(rot)[0]
    w = enb.KERNEL_WIDTH
    beta, coeffs = ef._es_kernel(w, ef.POLY_DEGREE)
    beta_pass, pass_coeffs = ef._es_kernel(w, ef.POLY_DEGREE, ef.PASS_BETA * w)
    npad, oy, ox = 108, 64, 12
    lattice, factors = ef._rotation_factors(rot)
    half = ef._rotated_psf_half(ef._lattice_rotate(psf, lattice), factors, npad, w, beta,
                                beta_pass)
    grid = np.zeros((2 * oy + 1, ox + oy + 1, enb.NLANE), np.float32)
    enb._rotated_psf_lanes(half[0], factors[0], oy, ox, pass_coeffs, grid)
    lanes = grid[..., 6].astype(float) + 1j * grid[..., 7]

    rng = np.random.default_rng(1)
    radius = np.concatenate([rng.uniform(0, 3.0, 150), rng.uniform(2.6, 3.1, 150)])
    theta = rng.uniform(-np.pi / 2, np.pi / 2, radius.size)  # the drawn half plane
    q = np.stack([radius * np.cos(theta), radius * np.sin(theta)], axis=1)
    got = np.empty(len(q), complex)
    wx, wy = np.empty(w), np.empty(w)
    for j, qq in enumerate(q):
        x0 = enb._weights(qq[0] * npad / (2 * np.pi), coeffs, wx) + ox
        y0 = enb._weights(qq[1] * npad / (2 * np.pi), coeffs, wy) + oy
        got[j] = wy @ lanes[y0:y0 + w, x0:x0 + w] @ wx
    y, x = np.meshgrid(np.arange(shape[0]) - shape[0] // 2,
                       np.arange(shape[1]) - shape[1] // 2, indexing="ij")
    pos = rot[0] @ np.stack([x.ravel(), y.ravel()])
    want = np.exp(-1j * q @ pos) @ psf[0].ravel()
    err = np.abs(got - want) / psf.sum()
    assert err.max() < 1e-5, err.max()
    # where B is below 1e-4 of B(0) (down to ~4e-7 near the band edge), its relative
    # error stays ~1e-4: a float32 transform's 1e-8 of B(0) would be 1e-2 there
    small = np.abs(want) < 1e-4 * psf.sum()
    assert small.sum() > 50
    rel = np.abs(got - want)[small] / np.abs(want[small])
    assert rel.max() < 1e-3, rel.max()


def test_rotated_psf_passes_match_the_second_gather(monkeypatch):
    """The two ways of the off-lattice noise path, the rotated PSF's passes (lanes 6, 7)
    and the per-point second gather (the fallback of skewed pixels), give the same
    images: each is exact to ~1e-5 of the noise sigma."""
    from mcalflow.metacal import engine_fourier as ef

    batch = noisy_batch(jacobian=rotated_jacobian(angle_deg=120.0, g1=0.03, g2=-0.02), n=6,
                        seed=21)
    cfg = MetacalConfig(engine="fourier")
    passes = get_metacal(batch, cfg)
    monkeypatch.setattr(ef, "_passes_fit", lambda factors, *a: np.zeros(len(factors), bool))
    gathered = get_metacal(batch, cfg)
    assert np.all(passes.flags == 0) and np.all(gathered.flags == 0)
    diff = np.abs(passes.images - gathered.images).max() / SIGMA
    assert 0 < diff < 5e-5, diff

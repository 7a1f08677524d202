"""A k-space renderer of the BDK simulation: GalSim's drawImage, batched and exact.

GalSim draws a BDK galaxy as two FFT convolutions per member, and 64% of the time goes
into the k-image of the 100 knots (a sum of 100 complex exponentials at every mode).
This renderer evaluates the same continuous profile in Fourier space once per member:

- the PSF (Moffat, sheared) times the pixel response is tabulated once per grid size;
- the bulge (de Vaucouleurs, FT tabulated once from GalSim at ``KVALUE_ACCURACY``) and
  the disk (exponential, analytic FT) are evaluated at the transformed wave vector
  ``T^T k`` of their shear, rotation and applied shear;
- the knots' transform ``sum_j w_j exp(-i k y_j)`` is separable in ``kx, ky``: one
  complex matrix product instead of a 100-term sum per mode;
- modes out to ``|k| < 2 pi / s`` (twice Nyquist; the PSF leaves < 1e-7 there) are
  folded onto the periodic lattice, which is what sampling at pixel centres does, and
  one inverse real FFT gives the stamp.

The periodic box is chosen per object so that the flux wrapped in from the neighbouring
copies is below ``WRAP_TOL`` times the noise sigma (de Vaucouleurs wings decide it for
large bulges). It shares no code with the metacal engine (the validation must stay
independent of the measurement); the agreement with GalSim's drawImage is a test
(``tests/test_kdraw.py``).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import special

from mcalflow.sims.galaxies import N_KNOTS, BDKParams
from mcalflow.sims.kdraw_nb import DEV, EXP, POINT, fold_kimage

#: tabulation of the de Vaucouleurs FT, ``q = k * hlr`` from 0 to DEV_QMAX
DEV_DQ = 0.01
DEV_QMAX = 400.0
KVALUE_ACCURACY = 1e-10
#: flux wrapped in from the periodic copies, in units of the noise sigma
WRAP_TOL = 1e-4
#: evaluated modes: ``|k| < KMAX_NYQUIST * pi / s``
KMAX_NYQUIST = 1.998
#: rings of |k| in which what the left-out modes hold is bounded
RINGS = 256
#: FFT sizes the periodic box is chosen from
SIZES = (64, 80, 96, 128, 160, 192, 256, 320, 384, 512, 640, 768, 1024, 1536, 2048)

EXP_HLR_R0 = 1.6783469900166605  # half-light radius / scale radius of an exponential
DEV_B = 7.669249442  # b_4 of the de Vaucouleurs profile, exp(-b ((r/re)^(1/4) - 1))
# total flux / (I_e re^2) of a de Vaucouleurs profile: 8 pi e^b Gamma(8) / b^8
DEV_NORM = 8.0 * np.pi * np.exp(DEV_B) * 5040.0 / DEV_B**8


@lru_cache(maxsize=1)
def dev_table() -> np.ndarray:
    """The de Vaucouleurs FT of unit flux and unit half-light radius at ``q = i DEV_DQ``
    (GalSim's Hankel transform, ``kvalue_accuracy = KVALUE_ACCURACY``)."""
    import galsim

    dev = galsim.DeVaucouleurs(half_light_radius=1.0,
                               gsparams=galsim.GSParams(kvalue_accuracy=KVALUE_ACCURACY))
    q = np.arange(int(round(DEV_QMAX / DEV_DQ)) + 3) * DEV_DQ
    return np.array([dev.kValue(float(v), 0.0).real for v in q])


def shear_matrix(g1: float, g2: float) -> np.ndarray:
    """GalSim's ``Shear(g1, g2).getMatrix()``: unit determinant, symmetric."""
    g2sq = g1 * g1 + g2 * g2
    return np.array([[1 + g1, g2], [g2, 1 - g1]]) / np.sqrt(1 - g2sq)


def rotation_matrix(theta: float) -> np.ndarray:
    """Counter-clockwise rotation by ``theta`` radians (GalSim's ``rotate``)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


@lru_cache(maxsize=16)
@lru_cache(maxsize=16)
def _lattice(n: int, scale: float, psf_key: tuple) -> tuple[np.ndarray, ...]:
    """Wave vectors of the half plane, the PSF x pixel transform on them, and what it
    holds in rings of ``|k|`` (``2 sum |psfk| / N^2`` per ring: the most a ring of modes
    of a unit-|f| profile adds to any pixel)."""
    dk = 2 * np.pi / (n * scale)
    kx = np.arange(n) * dk
    ky = np.arange(-(n - 1), n) * dk
    kmax = KMAX_NYQUIST * np.pi / scale
    kxx, kyy = np.meshgrid(kx, ky)
    kk = np.hypot(kxx, kyy)
    psfk = moffat_ft(kxx, kyy, *psf_key) * np.sinc(kxx * scale / (2 * np.pi)) \
        * np.sinc(kyy * scale / (2 * np.pi))
    psfk = np.where(kk < kmax, psfk, 0.0)
    edges = np.linspace(0.0, kmax, RINGS + 1)
    ring = np.minimum(np.searchsorted(edges, kk, side="right") - 1, RINGS - 1)
    held = np.bincount(ring.ravel(), weights=np.abs(psfk).ravel(), minlength=RINGS)
    return kx, ky, np.ascontiguousarray(psfk), edges, 2 * held[:RINGS] / n**2


@lru_cache(maxsize=1)
def _dev_envelope() -> np.ndarray:
    """``max_{q' >= q} |dev(q')|`` on the table's nodes: a decreasing bound."""
    return np.maximum.accumulate(np.abs(dev_table())[::-1])[::-1]


def _kmax2(edges: np.ndarray, held: np.ndarray, comps: list, knot_flux: float,
           tol: float) -> float:
    """``|k|^2`` beyond which the left-out modes add less than ``tol`` to any pixel.

    Each ring's modes are bounded by the PSF x pixel it holds times the largest ``|f|``
    of the profile on it: the flux of points and knots, a component's FT at its ring's
    inner edge stretched by the smallest singular value of its transform (the FTs are
    decreasing in ``q``: the exponential exactly, the de Vaucouleurs by its envelope).
    """
    k = edges[:-1]
    bound = np.full(k.shape, abs(knot_flux))
    for flux, kind, radius, t in comps:
        if kind == POINT:
            bound += abs(flux)
            continue
        q = k * radius * np.linalg.svd(t, compute_uv=False)[-1]
        if kind == EXP:
            bound += abs(flux) * (1 + q * q) ** -1.5
        else:
            env = _dev_envelope()
            bound += abs(flux) * env[np.minimum((q / DEV_DQ).astype(int), len(env) - 1)]
    tail = np.cumsum((held * bound)[::-1])[::-1]  # what rings >= i add
    out = np.flatnonzero(tail < tol)
    return float(edges[out[0]] ** 2) if out.size else float(edges[-1] ** 2)


def moffat_ft(kx: np.ndarray, ky: np.ndarray, beta: float, scale_radius: float,
              g1: float, g2: float) -> np.ndarray:
    """FT of a unit-flux, untruncated Moffat, sheared by (g1, g2).

    ``2 / Gamma(beta - 1) (k rd / 2)^(beta - 1) K_(beta - 1)(k rd)`` at ``|A k|``.
    """
    a = shear_matrix(g1, g2)
    ux = a[0, 0] * kx + a[1, 0] * ky
    uy = a[0, 1] * kx + a[1, 1] * ky
    z = np.hypot(ux, uy) * scale_radius
    nu = beta - 1.0
    with np.errstate(invalid="ignore", over="ignore"):
        out = 2.0 / special.gamma(nu) * (z / 2) ** nu * special.kv(nu, z)
    return np.where(z > 0, out, 1.0)


def _wrap_radius(sb0: float, profile, tol: float, rmax: float) -> float:
    """Smallest radius where ``sb0 * profile(r)`` drops below ``tol`` (bisection)."""
    if sb0 * profile(rmax) >= tol:
        return rmax
    lo, hi = 0.0, rmax
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if sb0 * profile(mid) >= tol:
            lo = mid
        else:
            hi = mid
    return hi


def box_size(comps: list[tuple[float, int, float, np.ndarray]], knot_radius: float,
             psf_radius: float, stamp: int, scale: float, tol: float) -> int:
    """FFT size of the periodic box: each stamp pixel's nearest copy of the profile
    (at ``N - stamp / 2`` pixels or more) holds less than ``tol`` per pixel.

    Parameters
    ----------
    comps : list of (flux, kind, scale radius, transform)
    knot_radius : float
        Largest distance of a knot from the centre [arcsec].
    psf_radius : float
        Radius beyond which the PSF wing is below tolerance [arcsec].
    stamp : int
    scale : float
    tol : float
        Absolute tolerance per pixel (four copies are counted).
    """
    pix = scale * scale
    reach = knot_radius
    for flux, kind, radius, t in comps:
        if kind == POINT or flux == 0:
            continue
        stretch = np.linalg.svd(t, compute_uv=False)[0] * radius
        if kind == EXP:
            sb0 = 4 * flux * pix / (2 * np.pi * radius**2)
            r = _wrap_radius(sb0, lambda x, a=stretch: np.exp(-x / a), tol, 2e3)
        else:
            sb0 = 4 * flux * pix / (DEV_NORM * radius**2)
            r = _wrap_radius(sb0, lambda x, a=stretch: np.exp(-DEV_B * ((x / a) ** 0.25 - 1)),
                             tol, 2e3)
        reach = max(reach, r)
    need = max(stamp, (reach + psf_radius) / scale + stamp / 2 + 1)
    for n in SIZES:
        if n >= need:
            return n
    return SIZES[-1]


class BDKRenderer:
    """Render BDK members in k space for one PSF, pixel scale and stamp size.

    Parameters
    ----------
    beta, fwhm, psf_g1, psf_g2 : float
        The Moffat PSF (untruncated) and its shear.
    stamp : int
        Stamp side (pixels).
    scale : float
        Pixel scale [arcsec].
    noise_sigma : float
        Pixel noise sigma; the wrap tolerance is ``WRAP_TOL`` of it (of 1 when 0).
    """

    def __init__(self, beta: float, fwhm: float, psf_g1: float, psf_g2: float, stamp: int,
                 scale: float, noise_sigma: float):
        import galsim

        rd = galsim.Moffat(beta=beta, fwhm=fwhm).scale_radius
        self.psf_key = (float(beta), float(rd), float(psf_g1), float(psf_g2))
        self.stamp, self.scale = int(stamp), float(scale)
        self.tol = WRAP_TOL * (noise_sigma if noise_sigma > 0 else 1.0)
        # the PSF wing: SB of a unit Moffat is (beta-1)/(pi rd^2) (1 + r^2/rd^2)^-beta
        stretch = np.linalg.svd(shear_matrix(psf_g1, psf_g2), compute_uv=False)[0] * rd
        self._psf_sb0 = 4 * (beta - 1) / (np.pi * rd**2) * scale**2
        self._psf_wing = lambda x: (1 + (x / stretch) ** 2) ** (-beta)
        self._psf_radius_cache: dict[float, float] = {}

    def psf_radius(self, flux: float) -> float:
        """Radius beyond which the PSF wing of ``flux`` is below tolerance [arcsec]."""
        key = float(2.0 ** np.ceil(np.log2(max(flux, 1e-300))))  # bins of a factor 2
        if key not in self._psf_radius_cache:
            self._psf_radius_cache[key] = _wrap_radius(key * self._psf_sb0, self._psf_wing,
                                                       self.tol, 2e3)
        return self._psf_radius_cache[key]

    def render(self, comps: list[tuple[float, int, float, np.ndarray]],
               knot_xy: np.ndarray | None, knot_flux: float, offset: tuple[float, float]
               ) -> np.ndarray:
        """The noiseless stamp of one member (pixel response included).

        Parameters
        ----------
        comps : list of (flux, kind, scale radius [arcsec], transform (2, 2))
            Smooth components: ``kind`` EXP (scale radius ``r0``), DEV (half-light
            radius) or POINT; ``transform`` maps the round profile's coordinates to the
            sky (shear, rotation, applied shear: ``x -> T x``).
        knot_xy : ndarray (n, 2) or None
            Knot positions on the sky [arcsec] (already transformed).
        knot_flux : float
            Total flux of the knots (each ``knot_flux / n``).
        offset : (float, float)
            Offset of the profile centre from the stamp's true centre, (x, y) pixels.

        Returns
        -------
        ndarray (stamp, stamp) float64
        """
        # Knots and smooth parts on their own boxes, as GalSim draws them: the knots
        # need none of the de Vaucouleurs wings' box, the wings none of the knots' sums.
        image = np.zeros((self.stamp, self.stamp))
        smooth = [c for c in comps if c[0] != 0]
        if smooth:
            reach = box_size(smooth, 0.0, self.psf_radius(sum(c[0] for c in smooth)),
                             self.stamp, self.scale, self.tol)
            image += self._draw(reach, smooth, None, 0.0, offset)
        if knot_xy is not None and knot_flux != 0:
            kr = float(np.hypot(knot_xy[:, 0], knot_xy[:, 1]).max())
            n = box_size([], kr, self.psf_radius(knot_flux), self.stamp, self.scale, self.tol)
            image += self._draw(n, [], knot_xy, knot_flux, offset)
        return image

    def _draw(self, n: int, comps: list, knot_xy: np.ndarray | None, knot_flux: float,
              offset: tuple[float, float]) -> np.ndarray:
        """One periodic box of side ``n``: fold, inverse FFT, cut the stamp out."""
        kx, ky, psfk, edges, held = _lattice(n, self.scale, self.psf_key)
        kmax2 = _kmax2(edges, held, comps, knot_flux if knot_xy is not None else 0.0,
                       self.tol)
        centre = (self.stamp - 1) / 2.0
        phx = np.exp(-1j * kx * ((centre + offset[0]) * self.scale))
        phy = np.exp(-1j * ky * ((centre + offset[1]) * self.scale))
        rows = np.zeros((len(comps), 5))
        for i, (flux, kind, radius, t) in enumerate(comps):
            q = (t @ t.T) * radius**2  # |T^T k|^2 r^2 = k^T (T T^T) k r^2
            rows[i] = (flux, kind, q[0, 0], q[0, 1], q[1, 1])
        pts = np.zeros((0, 2)) if knot_xy is None else np.ascontiguousarray(knot_xy, float)
        w = knot_flux / len(pts) if len(pts) else 0.0
        out = np.zeros((n, n // 2 + 1), complex)
        fold_kimage(psfk, kx, ky, phx, phy, rows, pts, w, dev_table(), DEV_DQ, kmax2, out)
        return np.fft.irfft2(out, s=(n, n))[:self.stamp, :self.stamp]


@lru_cache(maxsize=8)
def bdk_renderer(stamp: int, scale: float, noise_sigma: float) -> BDKRenderer:
    """The renderer of the BDK simulation's PSF (:func:`mcalflow.sims.psf.bdk_psf`)."""
    from mcalflow.sims.psf import BDK_PSF_BETA, BDK_PSF_FWHM, BDK_PSF_G2

    return BDKRenderer(BDK_PSF_BETA, BDK_PSF_FWHM, 0.0, BDK_PSF_G2, stamp, scale, noise_sigma)


def render_bdk(p: BDKParams, transform: np.ndarray, offset: tuple[float, float], stamp: int,
               scale: float, noise_sigma: float) -> np.ndarray:
    """The noiseless stamp of a BDK galaxy (or star), as
    :func:`mcalflow.sims.render.render_noiseless` draws it with GalSim.

    Parameters
    ----------
    p : BDKParams
    transform : ndarray (2, 2)
        The member's rotation and applied shear (``x -> transform x``).
    offset : (float, float)
        Profile centre from the stamp's true centre, (x, y) pixels.
    stamp : int
    scale : float
    noise_sigma : float
        Sets the wrap tolerance (:data:`WRAP_TOL`).
    """
    rend = bdk_renderer(stamp, scale, noise_sigma)
    if p.is_star:
        return rend.render([(p.flux, POINT, 0.0, np.eye(2))], None, 0.0, offset)
    t_bulge = transform @ shear_matrix(p.e1_bulge, p.e2_bulge)
    t_disk = transform @ shear_matrix(p.e1_disk, p.e2_disk)
    disk_flux = p.flux * (1.0 - p.fbulge)
    comps = [(p.flux * p.fbulge, DEV, p.hlr, t_bulge),
             (disk_flux * (1 - p.fknots), EXP, p.hlr / EXP_HLR_R0, t_disk)]
    knot_xy = None
    if p.fknots > 0:  # GalSim's knot positions, moved as GalSim moves them: x -> T x
        knot_xy = knot_points(p.hlr, p.knot_seed) @ t_disk.T
    return rend.render(comps, knot_xy, disk_flux * p.fknots, offset)


def knot_points(hlr: float, seed: int) -> np.ndarray:
    """Positions (n, 2) [arcsec] of the unsheared ``galsim.RandomKnots`` of a BDK disk."""
    import galsim

    return galsim.RandomKnots(N_KNOTS, half_light_radius=hlr, flux=1.0,
                              rng=galsim.BaseDeviate(seed)).points


__all__ = ["BDKRenderer", "DEV", "EXP", "POINT", "bdk_renderer", "box_size", "dev_table",
           "knot_points", "moffat_ft", "render_bdk", "rotation_matrix", "shear_matrix"]

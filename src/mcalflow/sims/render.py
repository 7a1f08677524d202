"""Render objects of a simulation: one galaxy, every member of the design.

Object ``i`` draws its randomness from independent streams
``np.random.default_rng([seed, stream, i])`` (parameters, noise, fixnoise field,
mask; fields of shear use ``[seed, FIELD, field]``), so any index range renders
identically alone or inside a larger run, whatever the chunking.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import galsim
import numpy as np

from mcalflow.sims import masks
from mcalflow.sims.config import SimConfig
from mcalflow.sims.cosmos import SizeFluxKDE
from mcalflow.sims.design import Member
from mcalflow.sims.galaxies import (
    BDKParams,
    RealGalaxySource,
    RGParams,
    build_bdk_components,
    draw_bdk,
)
from mcalflow.sims.kdraw import render_bdk, rotation_matrix, shear_matrix
from mcalflow.sims.paths import shared_file
from mcalflow.sims.psf import bdk_psf, draw_psf_image, draw_zernikes, rg_psf

PARAMS, NOISE, FIXNOISE, MASK, FIELD = range(5)
ROT90 = 90 * galsim.degrees

# The largest galaxies with de Vaucouleurs bulges need FFTs beyond GalSim's default
# limit of 8192 only rarely; allow them rather than fail.
GSPARAMS = galsim.GSParams(maximum_fft_size=16384)


def stream(cfg: SimConfig, kind: int, index: int) -> np.random.Generator:
    """The generator of one random stream of one object (or field)."""
    return np.random.default_rng([cfg.seed, kind, index])


@lru_cache(maxsize=8)
def _kde(flux_scale: float) -> SizeFluxKDE:
    return SizeFluxKDE.cosmos(flux_scale=flux_scale)


@lru_cache(maxsize=4)
def _rg_source(catalogs: tuple[tuple[str, str], ...]) -> RealGalaxySource:
    if not catalogs:
        catalogs = default_rg_catalogs()
    return RealGalaxySource(list(catalogs))


def default_rg_catalogs() -> tuple[tuple[str, str], ...]:
    """The small shared catalogs: 5 AEGIS and 2 COSMOS galaxies."""
    d = shared_file("galsim_real")
    return (("AEGIS_F814w_catalog.fits", str(d)), ("test_catalog.fits", str(d)))


@lru_cache(maxsize=4)
def _bdk_psf_image(size: int, scale: float) -> np.ndarray:
    return draw_psf_image(bdk_psf(), size, scale)


def field_shear(cfg: SimConfig, index: int) -> tuple[float, float]:
    """The field shear of object ``index`` (constant, or its field's random shear)."""
    if cfg.shear is not None:
        return cfg.shear
    rng = stream(cfg, FIELD, index // cfg.field_size)
    gabs = rng.uniform(cfg.field_gmin, cfg.field_gmax)
    phi = rng.uniform(0.0, np.pi)
    return float(gabs * np.cos(2 * phi)), float(gabs * np.sin(2 * phi))


@dataclass(frozen=True)
class ObjectDraw:
    """Everything drawn for one object, shared by all members of its group."""

    index: int
    params: BDKParams | RGParams
    dx: float
    dy: float
    shear: tuple[float, float]
    aberrations: np.ndarray | None
    mask_kind: str
    mask: np.ndarray


def draw_object(cfg: SimConfig, index: int) -> ObjectDraw:
    """Draw the parameters, offset, PSF and mask of object ``index``."""
    rng = stream(cfg, PARAMS, index)
    if cfg.kind == "bdk":
        params = draw_bdk(rng, _kde(cfg.flux_scale), cfg.stars, cfg.knots)
        aber = None
    else:
        params = _rg_source(cfg.catalogs).draw(rng, _kde(cfg.flux_scale))
        aber = draw_zernikes(rng)
    dx, dy = rng.uniform(-0.5, 0.5, 2)
    shape = (cfg.box_size, cfg.box_size)
    kind, mask = masks.draw_mask(stream(cfg, MASK, index), shape, cfg.bad_pixels, cfg.mask_rotate)
    g = field_shear(cfg, index)
    return ObjectDraw(index, params, float(dx), float(dy), g, aber, kind, mask)


def psf_image(cfg: SimConfig, obj: ObjectDraw) -> np.ndarray:
    """The object's PSF image (pixel included, unit sum)."""
    if obj.aberrations is None:
        return _bdk_psf_image(cfg.psf_size, cfg.scale)
    return draw_psf_image(rg_psf(obj.aberrations), cfg.psf_size, cfg.scale)


def _psf_profile(obj: ObjectDraw) -> galsim.GSObject:
    return bdk_psf() if obj.aberrations is None else rg_psf(obj.aberrations)


def member_offset(obj: ObjectDraw, member: Member) -> tuple[float, float]:
    """Offset (x, y) in pixels; rotating the scene by +90 deg maps (x, y) to (-y, x)."""
    return (-obj.dy, obj.dx) if member.rotate else (obj.dx, obj.dy)


def render_noiseless(cfg: SimConfig, obj: ObjectDraw, member: Member,
                     psf: galsim.GSObject | None = None) -> np.ndarray:
    """The noiseless, unmasked image of one member (pixel response included)."""
    g1, g2 = obj.shear
    if cfg.renderer == "kspace":
        if psf is not None:
            raise ValueError("the k-space renderer draws the simulation's own PSF; use "
                             "renderer='galsim' to draw with another")
        t = shear_matrix(member.sign * g1, member.sign * g2)
        if member.rotate:
            t = t @ rotation_matrix(np.pi / 2)
        return render_bdk(obj.params, t, member_offset(obj, member), cfg.box_size, cfg.scale,
                          cfg.noise_sigma)
    if cfg.kind == "bdk":
        parts = build_bdk_components(obj.params)
    else:
        parts = [_rg_source(cfg.catalogs).build(obj.params)]
    psf = _psf_profile(obj) if psf is None else psf
    image = galsim.ImageD(cfg.box_size, cfg.box_size, scale=cfg.scale)
    for gal in parts:
        if member.rotate:
            gal = gal.rotate(ROT90)
        gal = gal.shear(g1=member.sign * g1, g2=member.sign * g2)
        galsim.Convolve([gal, psf], gsparams=GSPARAMS).drawImage(
            image, offset=member_offset(obj, member), add_to_image=True)
    return image.array.copy()


def draw_noise(cfg: SimConfig, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Image noise and the independent fixnoise field of object ``index``."""
    shape = (cfg.box_size, cfg.box_size)
    noise = stream(cfg, NOISE, index).normal(0.0, cfg.noise_sigma, shape)
    fix = stream(cfg, FIXNOISE, index).normal(0.0, cfg.noise_sigma, shape)
    return noise, fix


def truth_row(obj: ObjectDraw) -> dict:
    """Per-object truth quantities (member-independent)."""
    p = asdict(obj.params)
    row = {"hlr": np.nan, "flux": p["flux"], "e_disk": np.nan, "e_bulge": np.nan,
           "e1_disk": np.nan, "e2_disk": np.nan, "e1_bulge": np.nan, "e2_bulge": np.nan,
           "fbulge": np.nan, "fknots": np.nan, "is_star": False, "rg_catalog": -1,
           "rg_index": -1, "rg_theta": np.nan}
    if isinstance(obj.params, BDKParams):
        if not p["is_star"]:
            row.update({k: p[k] for k in ("hlr", "e1_disk", "e2_disk", "e1_bulge", "e2_bulge",
                                          "fbulge", "fknots")})
            row["e_disk"] = float(np.hypot(p["e1_disk"], p["e2_disk"]))
            row["e_bulge"] = float(np.hypot(p["e1_bulge"], p["e2_bulge"]))
        row["is_star"] = p["is_star"]
    else:
        row.update(rg_catalog=p["catalog"], rg_index=p["index"], rg_theta=p["theta"])
    row.update(dx=obj.dx, dy=obj.dy, bad_pixel=obj.mask_kind)
    return row


#: noiseless images of a range, keyed by ``(sign, rotate)``: members that differ only in
#: the sign of the noise (``plus`` / ``plus_neg``) share one rendering
ModelCache = dict[tuple[int, bool], np.ndarray]


def model_key(member: Member) -> tuple[int, bool]:
    """What a member's noiseless image depends on besides the object: shear sign, rotation."""
    return (member.sign, member.rotate)


@dataclass(frozen=True)
class MemberStamp:
    """One member of one object, as written to its MEDS file or streamed.

    Attributes
    ----------
    image, noise, weight : ndarray (box, box) float64
        Noisy (masked) image, fixnoise field and inverse-variance weight.
    bmask : ndarray (box, box) int32
    psf : ndarray (psf, psf) float64
        PSF image, pixel included, unit sum.
    row0, col0 : float
        Object centre (zero-based pixels).
    model_s2n : float
        ``sqrt(sum m^2) / sigma`` of the noiseless rendering.
    model : ndarray (box, box) float64
        The noiseless, unmasked rendering (shared by members of equal :func:`model_key`).
    """

    image: np.ndarray
    noise: np.ndarray
    weight: np.ndarray
    bmask: np.ndarray
    psf: np.ndarray
    row0: float
    col0: float
    model_s2n: float
    model: np.ndarray


def render_object(cfg: SimConfig, obj: ObjectDraw, members: list[Member],
                  models: dict[tuple[int, bool], np.ndarray] | None = None
                  ) -> dict[str, MemberStamp]:
    """Every requested member of one object: the one place an object is rendered.

    The MEDS writer (:func:`render_range`, :mod:`mcalflow.sims.runner`) and the streamed
    source (:class:`mcalflow.sims.stream.SimulatedStamps`) both call this, so object
    ``k`` is the same stamp either way. The PSF image, the noise field and the fixnoise
    field are drawn once per object; the noiseless image once per :func:`model_key`
    (members differing only in the noise sign share it, exactly: it is the same array).

    Parameters
    ----------
    cfg : SimConfig
    obj : ObjectDraw
        From :func:`draw_object`.
    members : list of Member
    models : dict, optional
        Noiseless images already rendered for this object, keyed by :func:`model_key`;
        missing ones are rendered and added (the dict is updated in place).

    Returns
    -------
    dict
        ``{member name: MemberStamp}``.
    """
    models = {} if models is None else models
    psf_prof = None if cfg.renderer == "kspace" else _psf_profile(obj)
    psf_img = psf_image(cfg, obj)
    noise, fix = draw_noise(cfg, obj.index)
    centre = (cfg.box_size - 1) / 2.0
    ivar_ok = cfg.noise_sigma > 0
    ivar = 1.0 / cfg.noise_sigma**2 if ivar_ok else 1.0
    out = {}
    for m in members:
        key = model_key(m)
        if key not in models:
            models[key] = render_noiseless(cfg, obj, m, psf_prof)
        model = models[key]
        sgn = -1.0 if m.negate_noise else 1.0
        image, weight, bmask = masks.apply_mask(
            model + sgn * noise, np.full(model.shape, ivar), obj.mask)
        dx, dy = member_offset(obj, m)
        s2n = float(np.sqrt((model**2).sum()) / cfg.noise_sigma) if ivar_ok else np.inf
        out[m.name] = MemberStamp(image, sgn * fix, weight, bmask, psf_img, centre + dy,
                                  centre + dx, s2n, model)
    return out


@dataclass
class MemberArrays:
    """Stacked stamps of one member for a range of objects (before any selection)."""

    image: np.ndarray
    noise: np.ndarray
    weight: np.ndarray
    bmask: np.ndarray
    psf: np.ndarray
    row0: np.ndarray
    col0: np.ndarray
    model_s2n: np.ndarray  # sqrt(sum m^2) / sigma of the noiseless rendering

    def subset(self, keep: np.ndarray) -> MemberArrays:
        return MemberArrays(**{k: v[keep] for k, v in vars(self).items()})


def render_range(
    cfg: SimConfig,
    start: int,
    stop: int,
    members: list[Member] | None = None,
    keep: np.ndarray | None = None,
    models: ModelCache | None = None,
) -> tuple[list[dict], dict[str, MemberArrays]]:
    """Render objects ``start..stop`` for every member (:func:`render_object` each).

    Parameters
    ----------
    cfg : SimConfig
    start, stop : int
        Object index range.
    members : list of Member, optional
        Members to render (default all of the design).
    keep : ndarray of bool (stop - start,), optional
        Render only these objects (the others still get their truth row).
    models : dict, optional
        Noiseless images of the kept objects of this range (``(n_kept, box, box)`` per
        :func:`model_key`) from an earlier call; used instead of rendering, and the
        ones rendered here are added when complete (the dict is updated in place).

    Returns
    -------
    truth : list of dict
        One per-object truth row (member-independent quantities and ``id``).
    members : dict of MemberArrays
        Keyed by member name; only the kept objects, in index order.
    """
    members = cfg.members if members is None else members
    keep = np.ones(stop - start, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    models = {} if models is None else models
    n = int(keep.sum())
    shape = (n, cfg.box_size, cfg.box_size)
    out = {m.name: MemberArrays(
        image=np.empty(shape), noise=np.empty(shape), weight=np.empty(shape),
        bmask=np.empty(shape, np.int32), psf=np.empty((n, cfg.psf_size, cfg.psf_size)),
        row0=np.empty(n), col0=np.empty(n), model_s2n=np.empty(n)) for m in members}
    known = {key: arr for key, arr in dict(models).items() if arr.shape == shape}
    fresh = {key: np.empty(shape) for key in {model_key(m) for m in members} - set(known)}
    truth = []
    k = 0
    for index, wanted in zip(range(start, stop), keep, strict=True):
        obj = draw_object(cfg, index)
        truth.append({"id": index, "g1": obj.shear[0], "g2": obj.shear[1], **truth_row(obj)})
        if not wanted:
            continue
        stamps = render_object(cfg, obj, members, {key: arr[k] for key, arr in known.items()})
        for m in members:
            st, a = stamps[m.name], out[m.name]
            a.image[k], a.noise[k], a.weight[k], a.bmask[k] = st.image, st.noise, st.weight, \
                st.bmask
            a.psf[k], a.row0[k], a.col0[k], a.model_s2n[k] = st.psf, st.row0, st.col0, \
                st.model_s2n
            if model_key(m) in fresh:
                fresh[model_key(m)][k] = st.model
        k += 1
    models.update(fresh)  # whole arrays only: another thread never sees a partial one
    return truth, out

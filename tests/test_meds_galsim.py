"""MEDS files written by GalSim's own writer (``galsim.des.WriteMEDS``) read and measure right.

GalSim's writer describes the PSF by ``psf_box_size`` only (no row/col sizes, no PSF
centre), uses upper-case extension names, has no ``bmask_cutouts``, leaves ra/dec zero
and stores ``dudrow = dudy``, ``dudcol = dudx`` (MEDS row = y, col = x). A rotated and
sheared WCS read the wrong way round would bias the recovered shear far beyond the
noiseless tolerance, so the ring test below is the end-to-end check of the convention.
"""

from __future__ import annotations

import fitsio
import galsim
import galsim.des
import numpy as np
import pytest

from mcalflow import MetacalConfig, measure_batch
from mcalflow import flags as F
from mcalflow.config import TYPES
from mcalflow.io import MEDSError, MEDSFile, open_input
from mcalflow.metacal.wcs import galsim_wcs
from mcalflow.testing import PSF, brute_force_shear, ring_batch

G = 0.02
STAMP = 48
CONFIG = MetacalConfig(fixnoise=False)


def rotated_sheared_wcs(scale=0.26, angle_deg=25.0, g1=0.03, g2=-0.01) -> galsim.JacobianWCS:
    """A pixel scale with a WCS shear, rotated on the sky."""
    sheared = galsim.ShearWCS(scale, galsim.Shear(g1=g1, g2=g2)).jacobian()
    th = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return galsim.JacobianWCS(*(rot @ sheared.getMatrix()).ravel())


WCS = rotated_sheared_wcs()
#: what the file must give back: MEDS order [[dudrow, dudcol], [dvdrow, dvdcol]], row = y
MEDS_JAC = np.array([[WCS.dudy, WCS.dudx], [WCS.dvdy, WCS.dvdx]])


def write_galsim_meds(path, batch, wcs=WCS, psf_size=STAMP, psf=PSF):
    """One MultiExposureObject per object of ``batch`` (drawn with ``wcs``)."""
    psf_img = psf.drawImage(nx=psf_size, ny=psf_size, wcs=wcs)
    objs = []
    for i in range(len(batch)):
        objs.append(galsim.des.MultiExposureObject(
            [galsim.Image(batch.image[i], wcs=wcs)],
            weight=[galsim.Image(batch.weight[i], wcs=wcs)],
            psf=[psf_img], wcs=[wcs], id=int(batch.ids[i]) + 7,
            cutout_row=[float(batch.row0[i])], cutout_col=[float(batch.col0[i])],
        ))
    galsim.des.WriteMEDS(objs, str(path))
    return psf_img.array


@pytest.fixture(scope="module")
def rings(tmp_path_factory):
    """GalSim-written files of noiseless rings sheared by (G, 0) and (0, G)."""
    assert galsim_wcs(MEDS_JAC) == WCS  # ring_batch draws with this very WCS
    out = {}
    for comp, shear in ((0, (G, 0.0)), (1, (0.0, G))):
        batch = ring_batch(shear, jacobian=MEDS_JAC, stamp=STAMP)
        path = tmp_path_factory.mktemp("galsim") / f"ring{comp}.fits"
        psf = write_galsim_meds(path, batch)
        out[comp] = (str(path), batch, psf)
    return out


def test_galsim_file_reads_as_written(rings):
    path, batch, psf = rings[0]
    with fitsio.FITS(path) as f:
        names = [h.get_extname() for h in f]
        cols = f["object_data"].get_colnames()
    assert "IMAGE_CUTOUTS" in names and "BMASK_CUTOUTS" not in names
    assert "psf_row_size" not in cols and "psf_cutout_row" not in cols
    meds = open_input(path)
    assert isinstance(meds, MEDSFile) and len(meds) == len(batch)
    got = meds.read_batch(0, len(batch))
    assert not got.input_flags.any()
    np.testing.assert_array_equal(got.ids, batch.ids + 7)
    np.testing.assert_array_equal(got.image, batch.image)
    np.testing.assert_array_equal(got.weight, batch.weight)
    np.testing.assert_allclose(got.psf, np.broadcast_to(psf / psf.sum(), got.psf.shape))
    np.testing.assert_array_equal(got.jacobian, np.broadcast_to(MEDS_JAC, got.jacobian.shape))
    assert got.jacobian[0, 0, 1] != got.jacobian[0, 1, 0]  # a real test of the order
    np.testing.assert_array_equal(got.row0, batch.row0)
    np.testing.assert_array_equal(got.col0, batch.col0)
    np.testing.assert_array_equal(got.psf_row0, (STAMP - 1) / 2)
    np.testing.assert_array_equal(got.psf_col0, (STAMP - 1) / 2)
    assert got.bmask is None
    np.testing.assert_array_equal(got.ra, 0.0)


def _bias(files, jac=None):
    ms, cs = [], []
    for comp in (0, 1):
        got = MEDSFile(files[comp][0]).read_batch(0, len(files[comp][1]))
        if jac is not None:
            got = got.with_arrays(jacobian=jac(got.jacobian))
        table = measure_batch(got, CONFIG)
        assert table.num_rows == len(got)
        assert all(np.all(table.column(f"flags_{t}").to_numpy() == 0) for t in TYPES)
        g = brute_force_shear(table, step=CONFIG.step).g
        ms.append(g[comp] / G - 1)
        cs.append(g[1 - comp])
    return np.array(ms), np.array(cs)


def test_galsim_rotated_sheared_wcs_recovers_shear(rings):
    m, c = _bias(rings)
    print(f"GalSim-written MEDS, rotated sheared WCS: m = {m}, c = {c}")
    assert np.all(np.abs(m) < 1e-3), m
    assert np.all(np.abs(c) < 1e-5), c


def test_wrong_jacobian_order_would_be_caught(rings):
    """Reading dudrow/dudcol swapped (the 'diagonal' reading) fails the same tolerance."""
    m, c = _bias(rings, jac=lambda j: j[:, :, ::-1].copy())
    assert np.any(np.abs(m) > 1e-2) or np.any(np.abs(c) > 1e-3), (m, c)


def test_galsim_psf_box_size_is_the_image_size(tmp_path):
    """GalSim stores the *image* box size in psf_box_size: a smaller PSF is refused."""
    batch = ring_batch((0.0, 0.0), jacobian=MEDS_JAC, stamp=STAMP, profiles=("exp",), hlrs=(0.5,))
    path = str(tmp_path / "psf32.fits")
    write_galsim_meds(path, batch, psf_size=32)
    with pytest.raises(MEDSError) as err:
        MEDSFile(path)
    msg = str(err.value)
    assert path in msg and "psf_box_size" in msg and "1024" in msg, msg


def test_galsim_multi_epoch(tmp_path):
    wcs = [galsim.JacobianWCS(0.26, 0.02, -0.01, 0.25), galsim.JacobianWCS(0.25, -0.03, 0.02, 0.27)]
    objs = []
    for i, ncut in enumerate((1, 2, 2)):
        ims = [galsim.Gaussian(sigma=1.0 + 0.1 * j + 0.01 * i).drawImage(nx=32, ny=32, wcs=wcs[j])
               for j in range(ncut)]
        psfs = [galsim.Gaussian(sigma=0.5).drawImage(nx=32, ny=32, wcs=wcs[j]) for j in range(ncut)]
        objs.append(galsim.des.MultiExposureObject(ims, psf=psfs, id=100 + i))
    path = str(tmp_path / "epochs.fits")
    galsim.des.WriteMEDS(objs, path)
    meds = MEDSFile(path)
    for cut in (0, 1):
        got = meds.read_batch(0, 3, cutout=cut)
        for i, obj in enumerate(objs):
            if cut < obj.n_cutouts:
                assert got.input_flags[i] == 0
                np.testing.assert_array_equal(got.image[i], obj.images[cut].array)
                w = wcs[cut]
                np.testing.assert_array_equal(got.jacobian[i],
                                              [[w.dudy, w.dudx], [w.dvdy, w.dvdx]])
            else:  # the unused slot holds GalSim's sentinel start row 9999
                assert got.input_flags[i] & F.NO_GOOD_PIXELS
                assert not got.input_flags[i] & F.BAD_GEOMETRY

"""Tests of mcalflow.sims: designs, reproducibility, distributions, toy-model bias."""

from __future__ import annotations

import argparse
import json

import galsim
import numpy as np
import pandas as pd
import pytest
from scipy import stats

from mcalflow.sims import masks
from mcalflow.sims.config import SimConfig
from mcalflow.sims.design import Member, design_members
from mcalflow.sims.ellipticity import add_shear_distortion, add_shear_g, pe_modulus_cdf, sample_e
from mcalflow.sims.toy import ToyConfig, toy_catalog

ROUND_PSF = galsim.Moffat(beta=3.5, fwhm=0.9)


# ------------------------------------------------------------------ designs
def test_design_members_names_and_signs():
    names = [m.name for m in design_members(True, True, True)]
    assert names == ["plus", "minus", "plus_neg", "minus_neg",
                     "plus_rot", "minus_rot", "plus_rot_neg", "minus_rot_neg"]
    assert [m.sign for m in design_members(True)] == [1, -1]
    assert [m.name for m in design_members(False)] == ["sim"]
    with pytest.raises(ValueError):
        design_members(False, negate_noise=True)


@pytest.mark.needs_shared_data
def test_paired_members_share_and_negate_noise():
    from mcalflow.sims.render import draw_object, render_noiseless, render_range

    cfg = SimConfig(n=4, seed=3, shear=(0.02, 0.01), paired=True, negate_noise=True)
    _, out = render_range(cfg, 0, 4)
    for k in range(4):
        obj = draw_object(cfg, k)
        model = {m.name: render_noiseless(cfg, obj, m) for m in cfg.members}
        noise = out["plus"].image[k] - model["plus"]
        assert noise.std() == pytest.approx(cfg.noise_sigma, rel=0.15)
        # +g / -g: identical noise, so the difference is the noiseless difference
        np.testing.assert_allclose(out["plus"].image[k] - out["minus"].image[k],
                                   model["plus"] - model["minus"], atol=1e-10)
        assert not np.allclose(model["plus"], model["minus"])
        # negated members: exactly the negated image noise and fixnoise field
        np.testing.assert_allclose(out["plus_neg"].image[k] - model["plus"], -noise, atol=1e-10)
        np.testing.assert_allclose(out["minus_neg"].image[k] - model["minus"], -noise, atol=1e-10)
        np.testing.assert_array_equal(out["plus_neg"].noise[k], -out["plus"].noise[k])
        np.testing.assert_array_equal(out["minus"].noise[k], out["plus"].noise[k])
        # the fixnoise field is an independent realisation, not the image noise
        assert abs(np.corrcoef(out["plus"].noise[k].ravel(), noise.ravel())[0, 1]) < 0.15


@pytest.mark.needs_shared_data
def test_rotated_members_are_rotations_of_the_galaxy():
    from mcalflow.sims.render import draw_object, render_noiseless

    # rotating an image sheared by g by 90 degrees gives the rotated galaxy sheared by -g
    # (GalSim's drawImage, to use a round PSF; tests/test_kdraw.py checks the k-space
    # renderer's rotated members against it)
    cfg = SimConfig(n=3, seed=5, shear=(0.05, -0.03), paired=True, rotate=True,
                    renderer="galsim")
    plus, minus_rot, plus_rot = Member("plus"), Member("minus_rot", -1, False, True), \
        Member("plus_rot", 1, False, True)
    for k in range(3):
        obj = draw_object(cfg, k)
        a = render_noiseless(cfg, obj, plus, ROUND_PSF)
        b = render_noiseless(cfg, obj, minus_rot, ROUND_PSF)
        tol = 2e-4 * a.max()
        # GalSim's +90 degrees (x, y) -> (-y, x) is np.rot90(k=-1) of an [y, x] array
        np.testing.assert_allclose(np.rot90(a, k=-1), b, atol=tol)
        c = render_noiseless(cfg, obj, plus_rot, ROUND_PSF)
        assert np.abs(np.rot90(a, k=-1) - c).max() > 10 * tol  # the shear is applied


# ---------------------------------------------------------- reproducibility
@pytest.mark.needs_shared_data
def test_any_slice_regenerates_identically(tmp_path):
    from mcalflow.io.meds import MEDSFile
    from mcalflow.sims.render import render_range
    from mcalflow.sims.runner import run_sim

    cfg = SimConfig(n=40, seed=11, stars=0.2, bad_pixels=0.3)
    alone_truth, alone = render_range(cfg, 10, 20)
    run_sim(cfg, tmp_path, chunk_size=7, progress=False)  # chunks straddle 10 and 20
    batch = MEDSFile(tmp_path / "sim.fits").read_batch(10, 20)
    np.testing.assert_array_equal(batch.image, alone["sim"].image)
    np.testing.assert_array_equal(batch.noise, alone["sim"].noise)
    np.testing.assert_array_equal(batch.bmask, alone["sim"].bmask)
    np.testing.assert_array_equal(batch.ids, np.arange(10, 20))
    truth = pd.read_parquet(tmp_path / "truth.parquet").set_index("id")
    assert np.allclose(truth.loc[10:19, "flux"], [r["flux"] for r in alone_truth])


# ------------------------------------------------------------ distributions
def test_sample_e_follows_pe():
    rng = np.random.default_rng(0)
    e1, e2 = sample_e(rng, 0.2, 20000)
    mod = np.hypot(e1, e2)
    assert stats.kstest(mod, lambda x: pe_modulus_cdf(x, 0.2)).pvalue > 1e-3
    assert stats.kstest(mod, lambda x: pe_modulus_cdf(x, 0.24)).pvalue < 1e-6  # sensitive
    angle = (np.arctan2(e2, e1) / 2) % np.pi
    assert stats.kstest(angle / np.pi, "uniform").pvalue > 1e-3


@pytest.mark.needs_shared_data
def test_bdk_parameter_distributions():
    from mcalflow.sims.render import draw_object

    cfg = SimConfig(n=4000, seed=2, stars=0.1, bad_pixels=0.1)
    objs = [draw_object(cfg, i) for i in range(cfg.n)]
    p = [o.params for o in objs]
    gal = [q for q in p if not q.is_star]
    for sigma, e in ((0.2, [np.hypot(q.e1_disk, q.e2_disk) for q in gal]),
                     (0.1, [np.hypot(q.e1_bulge, q.e2_bulge) for q in gal])):
        assert stats.kstest(e, lambda x, s=sigma: pe_modulus_cdf(x, s)).pvalue > 1e-3
    for name in ("fbulge", "fknots"):
        assert stats.kstest([getattr(q, name) for q in gal], "uniform").pvalue > 1e-3
    for values, frac in (([q.is_star for q in p], 0.1),
                         ([o.mask_kind != "none" for o in objs], 0.1)):
        k, n = int(np.sum(values)), len(values)
        assert abs(k - frac * n) < 4 * np.sqrt(n * frac * (1 - frac))
    dx = np.array([o.dx for o in objs])
    assert stats.kstest(dx + 0.5, "uniform").pvalue > 1e-3


def test_masks_are_corrupted_and_rotatable():
    for i in range(50):
        kind, base = masks.draw_mask(np.random.default_rng(i), (48, 48), 1.0)
        kind_r, mask = masks.draw_mask(np.random.default_rng(i), (48, 48), 1.0, rotate=True)
        assert kind == kind_r and kind in ("pixel", "column")
        assert base.sum() == (1 if kind == "pixel" else 48)
        np.testing.assert_array_equal(mask, base | np.rot90(base))
        assert mask.sum() in ((1, 2) if kind == "pixel" else (95, 96))
    image, weight, bmask = masks.apply_mask(np.zeros((48, 48)), np.ones((48, 48)), mask)
    assert np.all(image[mask] == masks.BAD_VALUE) and np.all(weight[mask] == 0)
    assert np.all((bmask != 0) == mask)


def test_shear_addition_formulas():
    rng = np.random.default_rng(1)
    e = (lambda a: a[0] + 1j * a[1])(sample_e(rng, 0.3, 1000))
    g = 0.05 - 0.03j
    # the distortion formula applied to chi(e) equals chi of the g-type formula
    chi = 2 * e / (1 + np.abs(e) ** 2)
    es = add_shear_g(e, g)
    np.testing.assert_allclose(add_shear_distortion(chi, g), 2 * es / (1 + np.abs(es) ** 2),
                               atol=1e-12)
    # and both agree with GalSim's composition (``s1 + s2`` applies s2 first)
    gs = [(galsim.Shear(g1=g.real, g2=g.imag) + galsim.Shear(g1=x.real, g2=x.imag)).g1
          for x in e[:20]]
    np.testing.assert_allclose(gs, es[:20].real, atol=1e-12)


# ------------------------------------------------------- outputs and the CLI
@pytest.mark.needs_shared_data
def test_cli_writes_paired_meds_truth_and_sim_json(tmp_path):
    from mcalflow.io.meds import MEDSFile
    from mcalflow.sims import cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sim", "bdk", "--n", "6", "--shear", "0.02", "0", "--paired",
                              "--negate-noise", "--rotate", "--seed", "1", "--no-knots",
                              "--out", str(tmp_path), "--quiet"])
    assert args.func(args) == 0
    desc = json.loads((tmp_path / "sim.json").read_text())
    assert desc["kind"] == "bdk" and desc["n"] == 6 and desc["shear"] == [0.02, 0.0]
    assert len(desc["members"]) == 8
    ids = None
    for m in desc["members"]:
        assert m["sign"] == (1 if m["name"].startswith("plus") else -1)
        assert m["negate_noise"] == m["name"].endswith("_neg")
        batch = MEDSFile(tmp_path / m["file"]).read_batch(0, 6)
        ids = batch.ids if ids is None else ids
        np.testing.assert_array_equal(batch.ids, ids)
        np.testing.assert_array_equal(batch.patch, ids)
        assert batch.noise is not None
    truth = pd.read_parquet(tmp_path / "truth.parquet")
    assert len(truth) == 6 * 8
    g1 = truth.pivot(index="id", columns="member", values="g1")
    np.testing.assert_allclose(g1["plus"], 0.02)
    np.testing.assert_allclose(g1["minus_rot_neg"], -0.02)
    assert (truth.groupby("id")["group"].nunique() == 1).all()


@pytest.mark.needs_shared_data
def test_files_are_the_same_bytes_whatever_the_workers(tmp_path):
    """`mcalflow sim --workers 2` renders on the LocalCluster of `mcalflow run` and writes
    the bytes `--workers 1` writes in-process, with other chunks and both passes of the
    preselection."""
    from mcalflow.cli import main

    design = ["sim", "bdk", "--n", "14", "--seed", "3", "--shear", "0.02", "0", "--paired",
              "--stars", "0.2", "--bad-pixels", "0.3", "--preselect", "3", "--quiet"]
    assert main([*design, "--out", str(tmp_path / "one")]) == 0
    assert main([*design, "--out", str(tmp_path / "two"), "--workers", "2",
                 "--chunk-size", "4"]) == 0
    files = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "two").iterdir())
    assert {"plus.fits", "minus.fits", "truth.parquet", "sim.json"} <= set(files)
    for name in files:
        one, two = ((tmp_path / d / name).read_bytes() for d in ("one", "two"))
        assert one == two, name


def test_sim_without_a_cluster_has_no_dashboard(capsys):
    from mcalflow.cli import main

    argv = ["sim", "bdk", "--n", "2", "--out", "unused", "--dashboard-address", "127.0.0.1:0"]
    assert main(argv) == 2
    assert "--dashboard-address is for a LocalCluster" in capsys.readouterr().err


@pytest.mark.needs_shared_data
def test_preselection_removes_the_same_galaxies_from_all_members(tmp_path):
    pytest.importorskip("mcalflow.measure.am")
    from mcalflow.io.meds import MEDSFile
    from mcalflow.sims.runner import run_sim

    cfg = SimConfig(n=30, seed=7, paired=True, negate_noise=True, preselect=8.0, knots=False)
    desc = run_sim(cfg, tmp_path, chunk_size=10, progress=False)
    truth = pd.read_parquet(tmp_path / "truth.parquet")
    plus = truth[truth.member == "plus"]
    assert 0 < desc.n_written < cfg.n
    assert desc.n_written == plus.preselected.sum()
    assert (plus.s2n_presel[plus.preselected] > 8).all()
    kept = plus.id[plus.preselected].to_numpy()
    for m in desc.members:
        f = MEDSFile(tmp_path / f"{m.name}.fits")
        assert len(f) == len(kept)
        np.testing.assert_array_equal(f.read_batch(0, len(f)).ids, kept)


@pytest.mark.needs_shared_data
def test_rg_objects_and_fields():
    from mcalflow.sims.render import draw_noise, field_shear, render_range

    cfg = SimConfig(kind="rg", n=3, seed=1, shear=None, field_size=2)
    truth, out = render_range(cfg, 0, 3)
    img = out["sim"].image
    assert np.isfinite(img).all()
    model = img - np.array([draw_noise(cfg, i)[0] for i in range(3)])
    fluxes = np.array([r["flux"] for r in truth])
    # most of the flux lands on the 48x48 stamp (some wings fall outside)
    np.testing.assert_allclose(model.sum(axis=(1, 2)), fluxes, rtol=0.15)
    assert len({r["rg_index"] for r in truth}) >= 1
    g = np.array([field_shear(cfg, i) for i in range(40)])
    gabs = np.hypot(g[:, 0], g[:, 1])
    assert np.all((gabs >= 0.01) & (gabs <= 0.08))
    np.testing.assert_array_equal(g[0], g[1])
    assert not np.array_equal(g[0], g[2])


# -------------------------------------------------------------- toy model
def _toy_shear(tabs: list, comp: int = 1) -> float:
    """Metacal shear with selection response from a list of member catalogs."""
    num = den = cnt = 0.0
    p, m = ("1p", "1m") if comp == 1 else ("2p", "2m")
    for tab in tabs:
        c = {k: tab.column(k).to_numpy() for k in
             (f"e{comp}_noshear", f"e{comp}_{p}", f"e{comp}_{m}",
              "flags_noshear", f"flags_{p}", f"flags_{m}")}
        s0 = c["flags_noshear"] == 0
        e = c[f"e{comp}_noshear"]
        r_g = (c[f"e{comp}_{p}"][s0].mean() - c[f"e{comp}_{m}"][s0].mean()) / 0.02
        r_s = (e[c[f"flags_{p}"] == 0].mean() - e[c[f"flags_{m}"] == 0].mean()) / 0.02
        num += e[s0].sum()
        den += (r_g + r_s) * s0.sum()
        cnt += s0.sum()
    return num / den


def test_toy_model_nonlinearity_m_zero_alpha_one():
    cfg = ToyConfig()
    gammas = np.array([0.02, 0.04, 0.06, 0.08, 0.10])
    nblock, nper = 4, 100_000
    mvals = np.empty((len(gammas), nblock))
    for i, g in enumerate(gammas):
        for b in range(nblock):
            half = {}
            for sign in (1, -1):
                half[sign] = _toy_shear([toy_catalog(9, nper, (sign * g, 0.0), cfg, rot,
                                                     start=b * nper) for rot in (False, True)])
            mvals[i, b] = (half[1] - half[-1]) / (2 * g) - 1
    m = mvals.mean(axis=1)
    err = mvals.std(axis=1, ddof=1) / np.sqrt(nblock) + 1e-6
    design = np.column_stack([np.ones_like(gammas), gammas**2]) / err[:, None]
    coef, *_ = np.linalg.lstsq(design, m / err, rcond=None)
    cov = np.linalg.inv(design.T @ design)
    m0, alpha = coef
    sm, salpha = np.sqrt(np.diag(cov))
    assert salpha < 0.1, "toy test not decisive"
    assert abs(m0) < 4 * sm + 2e-5
    assert abs(alpha - 1) < 0.3


def test_toy_run_writes_members_and_sim_json(tmp_path):
    import pyarrow.parquet as pq

    from mcalflow.schema import catalog_schema
    from mcalflow.sims.design import SimDescription
    from mcalflow.sims.toy_run import run_toy

    run_toy(tmp_path, 1000, (0.04, 0.0), seed=3, paired=True, rotate=True)
    desc = SimDescription.read(tmp_path / "sim.json")
    assert [m.name for m in desc.members] == ["plus", "minus", "plus_rot", "minus_rot"]
    tabs = {m.name: pq.read_table(tmp_path / desc.files[m.name]) for m in desc.members}
    assert tabs["plus"].schema.names == catalog_schema().names
    # same noise in +g and -g; rotated members have the negated intrinsic shape
    e = {k: t.column("e1_noshear").to_numpy() for k, t in tabs.items()}
    np.testing.assert_allclose(np.mean(e["plus"] - e["minus"]), 2 * 0.6 * 0.04, rtol=0.05)
    truth = pd.read_parquet(tmp_path / "truth.parquet")
    assert np.corrcoef(e["plus"] - e["plus_rot"], truth["e1"])[0, 1] > 0.95
    np.testing.assert_array_equal(tabs["plus"].column("id"), tabs["minus_rot"].column("id"))


@pytest.mark.needs_shared_data
def test_truth_shear_has_the_sign_measured_in_the_meds_sky_frame(tmp_path):
    pytest.importorskip("mcalflow.measure.am")
    from mcalflow.io.meds import MEDSFile
    from mcalflow.measure.am import admom
    from mcalflow.sims.runner import run_sim

    g = (0.04, -0.03)
    cfg = SimConfig(n=30, seed=4, shear=g, paired=True, noise_sigma=0.0, knots=False)
    run_sim(cfg, tmp_path, progress=False)
    res = {}
    for name in ("plus", "minus"):
        b = MEDSFile(tmp_path / f"{name}.fits").read_batch(0, cfg.n)
        res[name] = admom(b.image, b.weight, b.jacobian, b.row0, b.col0)
    ok = (res["plus"]["flags"] == 0) & (res["minus"]["flags"] == 0)
    assert ok.mean() > 0.9
    de = [np.mean(res["plus"][k][ok] - res["minus"][k][ok]) / 2 for k in ("e1", "e2")]
    assert de[0] > 0 and de[1] < 0
    assert de[0] / de[1] == pytest.approx(g[0] / g[1], rel=0.3)

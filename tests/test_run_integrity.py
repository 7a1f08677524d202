"""Nothing silently wrong in a run directory: stale resumes, corrupt parts, bad cuts,
unwritable outputs, atomic sums, one run per directory, small inputs, sim directories."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
import time

import dask
import numpy as np
import pytest

from mcalflow.cli import main
from mcalflow.config import MetacalConfig
from mcalflow.io import list_parts, read_catalog, write_meds
from mcalflow.pipeline import RunSpec, run_survey, summarize_catalog
from mcalflow.pipeline.lock import RunLockedError, run_lock
from mcalflow.sims.design import SimDescription, design_members
from mcalflow.stamps import StampBatch
from mcalflow.stats.cuts import CutError, check_cuts
from mcalflow.testing import assert_tables_equal, exponential_batch

N = 24
BATCH = 8
CUTS = ("flags == 0",)


def _write(path, n=N, seed=4, shear=(0.02, 0.0), radec=True, patch=True) -> str:
    b = exponential_batch(n, shear, noise=5.0, seed=seed, ring=False)
    kw = {}
    if radec:
        rng = np.random.default_rng(seed)
        kw.update(ra=rng.uniform(10, 11, n), dec=rng.uniform(-1, 0, n))
    if patch:
        kw.update(patch=np.arange(n) % 4)
    batch = StampBatch.from_arrays(b.image, b.weight, b.psf, jacobian=b.jacobian, row0=b.row0,
                                   col0=b.col0, ids=b.ids + 1000 * seed, **kw)
    write_meds(str(path), batch, overwrite=True)
    return str(path)


def _spec(inputs, out, **kw) -> RunSpec:
    kw.setdefault("npatch", 4)
    return RunSpec(inputs=list(inputs), out=str(out), config=MetacalConfig(seed=3), cuts=CUTS,
                   batch_size=BATCH, **kw)


def _run(inputs, out, **kw) -> dict:
    with dask.config.set(scheduler="synchronous"):
        return run_survey(_spec(inputs, out, **kw), progress=False).summary


def _catalog(out):
    return read_catalog(os.path.join(out, "catalog")).sort_by("id")


# ---------------------------------------------------------------- 1. stale resume
def test_resume_refuses_a_replaced_input(tmp_path):
    gal = _write(tmp_path / "gal.fits", seed=4)
    out = tmp_path / "run"
    _run([gal], out)
    for p in list_parts(out / "catalog")[:2]:
        os.remove(p)
    time.sleep(0.01)
    _write(gal, seed=5)  # another file in the same place (as `mcalflow sim --overwrite`)
    with pytest.raises(ValueError, match=r"gal.fits changed since the run .* --overwrite"):
        _run([gal], out)
    # starting afresh measures the new file only
    _run([gal], out, overwrite=True)
    _run([gal], tmp_path / "fresh")
    assert_tables_equal(_catalog(out), _catalog(tmp_path / "fresh"))


def test_smaller_replacement_is_refused(tmp_path):
    gal = _write(tmp_path / "gal.fits", n=N)
    out = tmp_path / "run"
    _run([gal], out)
    _write(gal, n=N // 2, seed=6)
    with pytest.raises(ValueError, match="changed since"):
        _run([gal], out)


def test_parts_of_another_input_version_are_remeasured_without_run_json(tmp_path):
    """The token in each part's footer ties it to its input, even if run.json is gone."""
    gal = _write(tmp_path / "gal.fits", seed=4)
    out = tmp_path / "run"
    _run([gal], out)
    os.remove(out / "run.json")
    _write(gal, seed=5)
    summary = _run([gal], out)
    assert summary["resumed_parts"] == 0
    _run([gal], tmp_path / "fresh")
    assert_tables_equal(_catalog(out), _catalog(tmp_path / "fresh"))


# -------------------------------------------------------------- 3. corrupt parts
@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_corrupt_or_empty_parts_are_remeasured(tmp_path, damage):
    gal = _write(tmp_path / "gal.fits")
    ref = tmp_path / "ref"
    _run([gal], ref)
    out = tmp_path / "run"
    _run([gal], out)
    part = list_parts(out / "catalog")[1]
    data = open(part, "rb").read()
    with open(part, "wb") as fh:
        fh.write({"empty": b"", "truncated": data[: len(data) // 2],
                  "garbage": b"PAR1" + os.urandom(200)}[damage])
    # summarize does not trust it either: an error, not a crash
    with pytest.raises(RuntimeError, match="parts are complete"):
        summarize_catalog(str(out), ["all"])
    summary = _run([gal], out)
    assert summary["resumed_parts"] == len(list_parts(out / "catalog")) - 1
    assert_tables_equal(_catalog(out), _catalog(ref))


def test_part_with_wrong_row_count_is_remeasured(tmp_path):
    gal = _write(tmp_path / "gal.fits")
    out = tmp_path / "run"
    _run([gal], out)
    a, b = list_parts(out / "catalog")[:2]
    last = list_parts(out / "catalog")[-1]
    os.replace(a, last)  # a valid file with another range's rows (and token)
    summary = _run([gal], out)
    assert summary["resumed_parts"] == len(list_parts(out / "catalog")) - 2
    _run([gal], tmp_path / "fresh")
    assert_tables_equal(_catalog(out), _catalog(tmp_path / "fresh"))


# ------------------------------------------------------------------- 5. cuts
@pytest.mark.parametrize("cut", ["s2n", "nosuchcol > 1", "-(s2n > 10)", "flags",
                                 "~" * 10_000 + "(s2n > 1)", "(" * 300 + "s2n > 1" + ")" * 300])
def test_bad_cuts_are_refused_before_work(tmp_path, cut, capsys):
    with pytest.raises(CutError):
        check_cuts([cut])
    gal = _write(tmp_path / "gal.fits")
    out = tmp_path / "run"
    code = main(["run", gal, "--out", str(out), "--cut", cut, "--workers", "1"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("mcalflow run: error:") and err.count("\n") == 1
    assert not (out / "catalog").exists() or not list_parts(out / "catalog")


def test_good_cuts_pass_the_full_check():
    check_cuts(["s2n > 10 & T_ratio > 0.5 & flags == 0", "(flags & 4) == 0", "mfrac < 0.1",
                "all", "~(s2n < 5) | psf_T > 0"])


# ------------------------------------------------ 6. user errors before the cluster
def _cli_error(argv, capsys) -> str:
    t0 = time.perf_counter()
    code = main(argv)
    cap = capsys.readouterr()
    assert code == 2, cap
    assert "dask:" not in cap.out  # refused before a cluster started
    assert cap.err.startswith("mcalflow run: error:") and cap.err.count("\n") == 1, cap.err
    assert time.perf_counter() - t0 < 30
    return cap.err


def test_unwritable_out_is_one_error_line(tmp_path, capsys):
    gal = _write(tmp_path / "gal.fits")
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert "not a directory" in _cli_error(["run", gal, "--out", str(afile)], capsys)
    _cli_error(["run", gal, "--out", "/proc/mcalflow-out"], capsys)
    _cli_error(["run", gal, "--out", str(afile / "sub")], capsys)


def test_different_config_is_refused_before_the_cluster(tmp_path, capsys):
    gal = _write(tmp_path / "gal.fits")
    out = tmp_path / "run"
    _run([gal], out)
    err = _cli_error(["run", gal, "--out", str(out), "--seed", "9", "--batch-size", str(BATCH),
                      "--npatch", "4", "--cut", CUTS[0]], capsys)
    assert "different config" in err


# ------------------------------------------------------------ 7. atomic outputs
def test_failed_write_keeps_the_previous_outputs(tmp_path):
    """A write that fails (file size limit: what a full disk looks like) leaves the
    previous run.json, sums.nc and summary.json byte for byte, and no temporary files."""
    gal = _write(tmp_path / "gal.fits")
    out = tmp_path / "run"
    _run([gal], out)
    names = ("run.json", "sums.nc", "summary.json")
    before = {n: (out / n).read_bytes() for n in names}
    for limit in (2_000, 30_000):  # fails at run.json, then later at sums.nc/summary.json
        script = textwrap.dedent(f"""
            import resource, signal, dask
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
            from mcalflow.config import MetacalConfig
            from mcalflow.pipeline import RunSpec, run_survey
            spec = RunSpec(inputs=[{gal!r}], out={str(out)!r}, config=MetacalConfig(seed=3),
                           cuts={CUTS!r}, npatch=4, batch_size={BATCH})
            with dask.config.set(scheduler="synchronous"):
                run_survey(spec, progress=False)
        """)
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
        assert proc.returncode != 0 and "File too large" in proc.stderr, proc.stderr[-2000:]
        assert {n: (out / n).read_bytes() for n in names} == before
        leftovers = [n for d in (out, out / "catalog") for n in os.listdir(d) if n.endswith(".tmp")]
        assert leftovers == []


def test_outputs_have_the_same_file_mode(tmp_path):
    gal = _write(tmp_path / "gal.fits")
    out = tmp_path / "run"
    _run([gal], out)
    mode = stat.S_IMODE(os.stat(out / "summary.json").st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask
    for p in list_parts(out / "catalog") + [str(out / "sums.nc"), str(out / "run.json")]:
        assert stat.S_IMODE(os.stat(p).st_mode) == mode, p


# ---------------------------------------------------------- 8. one run per directory
def test_second_run_on_the_same_directory_is_refused(tmp_path, capsys):
    gal = _write(tmp_path / "gal.fits")
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mcalflow.pipeline.lock import run_lock\n"
         f"with run_lock({str(out)!r}):\n    print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        err = _cli_error(["run", gal, "--out", str(out)], capsys)
        assert f"pid {holder.pid}" in err and "in use by another mcalflow run" in err
        with pytest.raises(RunLockedError):
            _run([gal], out)
    finally:
        holder.kill()
        holder.wait()
    _run([gal], out)  # the kernel released the dead holder's lock
    with run_lock(str(out)), run_lock(str(out)):  # re-entrant in one process
        pass


# -------------------------------------------------------------- 12. small inputs
@pytest.mark.parametrize("radec", [True, False])
def test_fewer_objects_than_patches_and_degenerate_positions(tmp_path, radec,
                                                            noisy_exponentials):
    """GalSim's writer leaves ra = dec = 0; 10 objects for the default 100 patches."""
    gal = tmp_path / "small.fits"
    b = noisy_exponentials(10)
    kw = dict(ra=np.zeros(10), dec=np.zeros(10)) if not radec else \
        dict(ra=np.linspace(10, 11, 10), dec=np.linspace(0, 1, 10))
    write_meds(str(gal), StampBatch.from_arrays(b.image, b.weight, b.psf, **kw))
    summary = _run([str(gal)], tmp_path / "run", npatch=100)
    assert "by object id" in summary["patches"]
    assert summary["flag_counts"]["total"] == 10
    assert read_catalog(tmp_path / "run" / "catalog").num_rows == 10


# ------------------------------------------------------------- 13. sim directories
def _sim_dir(path, paired=True) -> str:
    os.makedirs(path)
    members = design_members(paired)
    files = {}
    for m in members:
        files[m.name] = f"{m.name}.fits"
        _write(os.path.join(path, files[m.name]), shear=(0.02 * m.sign, 0.0), seed=4)
    SimDescription(kind="exp", n=N, seed=4, shear=[0.02, 0.0], noise_sigma=5.0,
                   members=members, files=files).write(os.path.join(path, "sim.json"))
    return str(path)


def test_sim_directory_without_paired_flag(tmp_path):
    sim = _sim_dir(tmp_path / "sim")
    summary = _run([sim], tmp_path / "run")
    assert summary["true_shear"] == [0.02, 0.0] and summary["mc_selection_corrected"]
    paired = _run([sim], tmp_path / "paired", paired=True)
    assert json.dumps(paired["mc_selection_corrected"]) == json.dumps(
        summary["mc_selection_corrected"])
    single = _sim_dir(tmp_path / "single", paired=False)
    assert "estimates" in _run([single], tmp_path / "run1")


def test_read_only_out_is_one_error_line(tmp_path, capsys):
    """A read-only mount (needs root to make one here: skipped elsewhere)."""
    src, mnt = tmp_path / "src", tmp_path / "ro"
    src.mkdir()
    mnt.mkdir()
    ok = subprocess.run(["mount", "--bind", str(src), str(mnt)], capture_output=True)
    if ok.returncode != 0:
        pytest.skip(f"cannot bind-mount here: {ok.stderr.decode().strip()}")
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", str(mnt)]).returncode != 0:
            pytest.skip("cannot remount read-only here")
        gal = _write(tmp_path / "gal.fits")
        assert "Read-only" in _cli_error(["run", gal, "--out", str(mnt / "run")], capsys)
        assert "not writable" in _cli_error(["run", gal, "--out", str(mnt)], capsys)
    finally:
        subprocess.run(["umount", str(mnt)])


# ------------------------------------------------ the whole command on corrupt files
def test_corrupt_files_through_the_command(tmp_path, capsys):
    """`mcalflow run` end to end: a refused file is one error line (exit 2, no parts);
    one bad object in an accepted file is one flagged row and every object has its row."""
    from meds_corrupt import set_card, set_column, small_batch

    from mcalflow import flags as F

    batch = small_batch(8)
    cases = {
        "box40": lambda p: set_column(p, "box_size", 20),  # every box_size wrong: refused
        "utf8": lambda p: set_card(p, "object_data", "TTYPE1", b"'\xff\xfe\xfd'"),
        "onejac": lambda p: set_column(p, "dudcol", np.nan, index=[3]),
        "onestart": lambda p: set_column(p, "start_row", 10**9, index=[5]),
    }
    for name, corrupt in cases.items():
        path = str(tmp_path / f"{name}.fits")
        write_meds(path, batch)
        corrupt(path)
        out = tmp_path / f"run-{name}"
        code = main(["run", path, "--out", str(out), "--workers", "1", "--npatch", "2",
                     "--no-progress"])
        cap = capsys.readouterr()
        assert "Traceback" not in cap.err, (name, cap.err)
        if code == 2:
            assert name in ("box40", "utf8"), (name, cap.err)
            assert cap.err.startswith("mcalflow run: error:") and cap.err.count("\n") == 1
            assert path in cap.err
            assert not (out / "catalog").exists() or not list_parts(out / "catalog")
        else:
            assert code == 0 and name in ("onejac", "onestart"), (name, cap.err)
            cat = _catalog(out)
            assert cat.num_rows == len(batch)
            flags = cat.column("flags").to_numpy()
            bad = 3 if name == "onejac" else 5
            assert flags[bad] & F.BAD_GEOMETRY
            assert np.count_nonzero(flags & F.BAD_GEOMETRY) == 1


def test_inputs_with_the_same_file_name_are_refused(tmp_path):
    """Parts are named by input stem: a/gal.fits and b/gal.fits would overwrite each
    other's parts and one input's rows would be missing from the catalog."""
    for d in ("a", "b"):
        os.makedirs(tmp_path / d)
    a = _write(tmp_path / "a" / "gal.fits", seed=4)
    b = _write(tmp_path / "b" / "gal.fits", seed=5)
    with pytest.raises(ValueError, match="same file name"):
        _run([a, b], tmp_path / "run")

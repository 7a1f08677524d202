"""The calibration dashboard: its sums-only data layer, and the page in a real browser.

The browser tests (headless Chromium driven by Selenium) are skipped, saying why, where
Chromium, its driver, Selenium or Panel is missing (``.ci/run`` installs the Debian
packages ``chromium`` and ``chromium-driver`` where it can).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time

import dask
import numpy as np
import pytest

from mcalflow.cli import main
from mcalflow.config import MetacalConfig
from mcalflow.dashboard.derived import patch_values, sn_points, sn_series
from mcalflow.dashboard.tables import cut_rows, cuts_table
from mcalflow.io import write_meds
from mcalflow.pipeline import RunSpec, run_survey, summarize_catalog, summarize_sums
from mcalflow.pipeline.live import (
    Progress,
    ProgressRecord,
    read_progress,
    tree_reduce,
    write_progress,
)
from mcalflow.pipeline.saved_cuts import load_saved_cuts, save_cuts
from mcalflow.stamps import StampBatch
from mcalflow.stats.bias import paired_mc
from mcalflow.stats.cuts import CutError
from mcalflow.stats.estimate import jackknife_cov
from mcalflow.stats.report import RunReport
from mcalflow.stats.sums import ShearSums
from mcalflow.testing import paired_synthetic_sums, synthetic_catalog

N = 64
CUTS = ("flags == 0", "s2n > 10 & flags == 0")
NEW_CUT = "s2n > 15 & T_ratio > 1.2 & flags == 0"
UNSAFE_CUT = "__import__('os').system('touch HACKED')"
#: JavaScript: every element matching a selector, inside shadow roots too (Bokeh and
#: Panel render each component in its own shadow DOM)
DEEP_ALL = """
const out = [];
function walk(root) {
  root.querySelectorAll(arguments[0]).forEach(e => out.push(e));
  root.querySelectorAll('*').forEach(e => { if (e.shadowRoot) walk(e.shadowRoot); });
}
walk(document);
return out;
""".replace("arguments[0]", "SEL")


def _browser_paths() -> tuple[str, str]:
    chrome = next((p for p in map(shutil.which, ("chromium", "chromium-browser",
                                                 "google-chrome")) if p), None)
    driver = shutil.which("chromedriver") or next(
        (p for p in ("/usr/lib/chromium/chromedriver", "/usr/bin/chromedriver")
         if os.path.exists(p)), None)
    if chrome is None or driver is None:
        pytest.skip("headless Chromium and chromedriver are needed for the browser tests "
                    "(apt-get install chromium chromium-driver)")
    return chrome, driver


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    pytest.importorskip("panel", reason="the dashboard needs Panel (pip install 'mcalflow[test]')")
    webdriver = pytest.importorskip("selenium.webdriver",
                                    reason="browser tests need Selenium (pip install selenium)")
    chrome, driver = _browser_paths()
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--disable-gpu", "--window-size=1400,1700",
                # the profile under pytest's tmp (Chromium otherwise leaves one in /tmp)
                f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"):
        opts.add_argument(arg)
    opts.binary_location = chrome
    try:
        drv = webdriver.Chrome(service=Service(driver), options=opts)
    except Exception as err:  # noqa: BLE001 - a broken install is a skip, not a failure
        pytest.skip(f"headless Chromium does not start here: {str(err).splitlines()[0]}")
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


# ------------------------------------------------------------------ from sums only
SN_CUTS = ["s2n > 10", "s2n > 15", "all"]


def _paired_sums(n=20_000, npatch=12) -> ShearSums:
    """Synthetic paired sums (no images): the same galaxies sheared by +g and -g."""
    return paired_synthetic_sums(SN_CUTS, (0.02, 0.0), n=n, seed=5, npatch=npatch, nring=2)


def test_tree_reduce_groups_as_the_dask_bag_reduction():
    """The run's final totals add in the order of build_graph's bag reduction."""
    import dask.bag as db

    for n in (1, 5, 8, 9, 64, 65, 200):
        items = [f"{i}," for i in range(n)]
        ours = tree_reduce(items, lambda group: "(" + "".join(group) + ")")
        bag = db.from_sequence(items, partition_size=1).reduction(
            lambda part: "".join(part), lambda parts: "(" + "".join(parts) + ")",
            split_every=8)
        assert ours == bag.compute(scheduler="sync"), n


def test_progress_file_round_trip(tmp_path):
    sums = _paired_sums(2000)
    report = RunReport.from_table(synthetic_catalog(100, seed=1, npatch=12) | {
        "flags": np.zeros(100, np.int64), "mfrac": np.zeros(100),
        **{f"flags_{t}": np.zeros(100, np.int64) for t in ("noshear", "1p", "1m", "2p", "2m")},
    }, 0.01, 12)
    record = ProgressRecord("running", "abc", 1.0, 2.0, 3, 10, 30, 3000, "http://x/status")
    centers = np.column_stack([np.linspace(0, 11, 12), np.linspace(-5, 5, 12)])
    write_progress(str(tmp_path), Progress(sums, report, record, centers))
    back = read_progress(str(tmp_path / "progress.npz"))
    assert back.sums == sums and back.report.dataset.identical(report.dataset)
    assert back.record == record and np.array_equal(back.centers, centers)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not an mcalflow progress file"):
        read_progress(str(tmp_path / "bad.npz"))


def test_paired_tables_and_patches_come_from_the_sums():
    sums = _paired_sums()
    rows = cut_rows(sums, (0.02, 0.0))
    summary = summarize_sums(sums, (0.02, 0.0))
    assert json.dumps(rows.mc["selection_corrected"]) == json.dumps(
        summary["mc_selection_corrected"])  # NaN (m2 for g2 = 0) compares as text
    assert 'data-cut="s2n &gt; 10"' in cuts_table([rows])  # cut expressions escaped
    # the sky map's leave-one-out m are the jackknife samples of paired_mc's error
    mc = paired_mc(sums, (0.02, 0.0))
    loo = patch_values(sums, "s2n > 10", "leave-one-out m", (0.02, 0.0))
    err = np.sqrt(jackknife_cov(loo["value"][:, None])[0, 0])
    assert err == pytest.approx(mc.loc["s2n > 10", "m_err"], rel=1e-10)
    assert loo["total"] == pytest.approx(mc.loc["s2n > 10", "m"], rel=1e-10, abs=1e-14)
    n = patch_values(sums, "all", "N")
    assert n["N"].sum() == int(sums.dataset["nobj"].sel(cut="all", type="noshear").sum())
    points = sn_series(sn_points([sums], (0.02, 0.0)))
    assert sorted({p.threshold for p in points}) == [10.0, 15.0]
    assert {p.corrected for p in points} == {True, False}


def test_saved_cuts_are_checked(tmp_path):
    save_cuts(str(tmp_path), [" s2n > 12", "s2n > 12", "flags == 0"])
    assert load_saved_cuts(str(tmp_path)) == ["s2n > 12", "flags == 0"]
    with pytest.raises(CutError):
        save_cuts(str(tmp_path), ["__import__('os')"])
    (tmp_path / "cuts.json").write_text(json.dumps({"cuts": ["open('x')"]}))
    with pytest.raises(CutError):
        load_saved_cuts(str(tmp_path))
    assert load_saved_cuts(str(tmp_path / "none")) == []


# ------------------------------------------------------------------------ in a browser
def _batch(good: StampBatch, ra_dec: bool = True, repeat: int = 1) -> StampBatch:
    """``good`` (the conftest's noisy exponentials) with one NaN stamp, sky positions and
    ``repeat`` copies."""
    n = len(good)
    image = good.image.copy()
    image[3] = np.nan  # one flagged object
    rng = np.random.default_rng(7)
    total = n * repeat
    kw = dict(ra=rng.uniform(30, 33, total), dec=rng.uniform(-2, 0, total)) if ra_dec else {}
    return StampBatch.from_arrays(np.tile(image, (repeat, 1, 1)),
                                  np.tile(good.weight, (repeat, 1, 1)),
                                  np.tile(good.psf, (repeat, 1, 1)),
                                  ids=np.arange(total), **kw)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, noisy_exponentials) -> str:
    """A finished small run (in-process, synchronous scheduler: a few seconds)."""
    root = tmp_path_factory.mktemp("dash")
    meds = str(root / "survey.fits")
    write_meds(meds, _batch(noisy_exponentials(N)))
    spec = RunSpec(inputs=[meds], out=str(root / "run"), config=MetacalConfig(seed=3),
                   cuts=CUTS, npatch=8, batch_size=8)
    with dask.config.set(scheduler="synchronous"):
        run_survey(spec, progress=False)
    return spec.out


def _serve(args: list[str]) -> tuple[subprocess.Popen, list[str]]:
    """Start ``mcalflow ARGS`` and collect its output lines in a thread."""
    proc = subprocess.Popen([sys.executable, "-m", "mcalflow.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []

    def read():
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    return proc, lines


def _wait_for(what, timeout: float, message: str, interval: float = 0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = what()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s: {message}")


def _url_from(lines: list[str], pattern: str, proc, timeout: float = 300.0) -> str:
    def found():
        if proc.poll() is not None:
            raise AssertionError("the server exited:\n" + "".join(lines))
        for line in lines:
            m = re.search(pattern, line)
            if m:
                return m.group(1)
        return None

    return _wait_for(found, timeout, "no URL printed:\n" + "".join(lines))


def _deep(drv, selector: str) -> list:
    return drv.execute_script(DEEP_ALL.replace("SEL", json.dumps(selector)))


def _cells(drv, row_selector: str) -> dict:
    """``{(cut, col): (value, err)}`` of the number cells of the matching table rows."""
    script = DEEP_ALL.replace("SEL", json.dumps(row_selector)) + """;
    """
    rows = drv.execute_script(script.replace("return out;", """
      return out.map(r => [r.getAttribute('data-cut'),
        Array.from(r.querySelectorAll('td[data-col]')).map(td => [td.getAttribute('data-col'),
          td.getAttribute('data-value'), td.getAttribute('data-err'), td.textContent])]);"""))
    out = {}
    for cut, cells in rows:
        for col, value, err, text in cells:
            out[(cut, col)] = (float(value), None if err is None else float(err), text)
    return out


def _text(drv, selector: str) -> str:
    """Text of the matching elements, read in one script (the page redraws meanwhile)."""
    script = DEEP_ALL.replace("SEL", json.dumps(selector)).replace(
        "return out;", "return out.map(e => e.textContent.trim()).join(' ');")
    return drv.execute_script(script)


def drv_attr(drv, selector: str, name: str) -> str:
    """Attribute ``name`` of the first matching element ("" when none)."""
    script = DEEP_ALL.replace("SEL", json.dumps(selector)).replace(
        "return out;", f"return out.length ? out[0].getAttribute({json.dumps(name)}) : '';")
    return drv.execute_script(script) or ""


def _check_row(cells: dict, cut: str, est: dict) -> None:
    for col in ("N", "R11", "R22", "RS11", "RS22", "g1", "g2"):
        value, err, text = cells[(cut, col)]
        assert value == pytest.approx(float(est[col]), rel=1e-12, abs=1e-15), (cut, col)
        if col in ("g1", "g2"):
            assert err == pytest.approx(float(est[f"{col}_err"]), rel=1e-12), (cut, col)
    assert f"{float(est['g1']):.4e}" in cells[(cut, "g1")][2]  # shown rounded


def test_dashboard_of_a_finished_run(browser, finished_run, tmp_path):
    """Numbers equal summary.json; a new cut gets summarize's numbers; an unsafe cut is an
    error on the page; saved cuts are listed by `mcalflow summarize`."""
    out = finished_run
    from mcalflow.dashboard.server import free_port

    port = free_port()
    proc, lines = _serve(["dashboard", out, "--port", str(port), "--workers", "1"])
    try:
        url = _url_from(lines, r"mcalflow dashboard: (http://\S+)", proc)
        assert url == f"http://127.0.0.1:{port}/"
        browser.get(url)
        summary = json.loads(open(os.path.join(out, "summary.json")).read())
        cells = _wait_for(lambda: _cells(browser, 'tr[data-source="run"]'), 30,
                          "the cut table did not appear")
        for est in summary["estimates"]:
            _check_row(cells, est["cut"], est)
        assert _text(browser, '[data-field="parts"]') == "8 / 8"
        assert _text(browser, '[data-field="state"]') == "finished"
        bad = _text(browser, '#flags-table tr[data-bit="BAD_IMAGE"] td[data-col="any"]')
        assert int(bad) == summary["flag_counts"]["BAD_IMAGE"]

        # a new cut: typed, Enter; a progress row while it is computed, then its numbers
        box = _deep(browser, "input[type=text]")[0]
        box.send_keys(NEW_CUT + "\n")
        _wait_for(lambda: "added" in _text(browser, "p.info"), 10, "no confirmation")
        _wait_for(lambda: _deep(browser, f'tr.pending[data-cut="{NEW_CUT}"] .spinner')
                  or _deep(browser, 'tr[data-source="added"]'), 10, "no progress indicator")
        added = _wait_for(lambda: _cells(browser, 'tr[data-source="added"]'), 60,
                          "the new cut's row did not appear:\n" + "".join(lines))
        with dask.config.set(scheduler="synchronous"):
            ref, _ = summarize_catalog(out, [NEW_CUT])
        _check_row(added, NEW_CUT, ref.estimate().reset_index().iloc[0].to_dict())

        # an unsafe cut: the parser's error, inline, and nothing evaluated
        box = _deep(browser, "input[type=text]")[0]
        box.send_keys(UNSAFE_CUT + "\n")
        error = _wait_for(lambda: _text(browser, "#cut-error"), 10, "no error for a bad cut")
        assert "not allowed" in error or "function call" in error, error
        assert not os.path.exists("HACKED") and not os.path.exists(os.path.join(out, "HACKED"))

        # saved cuts: cuts.json, listed and included by `mcalflow summarize`
        save = [b for b in _deep(browser, "button") if "Save cuts" in (b.text or "")][0]
        save.click()
        _wait_for(lambda: _text(browser, "#cut-saved"), 10, "no confirmation of the save")
        assert json.loads(open(os.path.join(out, "cuts.json")).read()) == {"cuts": [NEW_CUT]}
        _wait_for(lambda: _deep(browser, ".badge-saved"), 10, "the row is not marked saved")
        assert "dashboard error" not in _text(browser, "p.error")
        browser.save_screenshot(str(tmp_path / "dashboard.png"))
        assert os.path.getsize(tmp_path / "dashboard.png") > 20_000
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_summarize_includes_saved_cuts(finished_run, capsys):
    from mcalflow.pipeline.saved_cuts import save_cuts

    save_cuts(finished_run, [NEW_CUT])
    assert main(["summarize", finished_run, "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert f"saved cuts ({finished_run}/cuts.json): {NEW_CUT}" in text
    assert NEW_CUT in text.split("saved cuts")[1]


def test_dashboard_watches_a_live_run(browser, tmp_path, noisy_exponentials):
    """`mcalflow run --dashboard`: the page's progress advances while parts land."""
    meds = str(tmp_path / "big.fits")
    write_meds(meds, _batch(noisy_exponentials(N), repeat=6))  # 384 objects, 48 parts
    out = tmp_path / "live"
    # the GalSim engine (~30 ms per object) keeps the run on the page for ~10 s whatever
    # the kernel caches hold: with warm caches the Fourier engine measured all 384 objects
    # in ~3 s, before the page had rendered once
    proc, lines = _serve(["run", meds, "--out", str(out), "--workers", "1", "--batch-size",
                          "8", "--npatch", "8", "--engine", "galsim", "--dashboard",
                          "--no-progress"])
    try:
        url = _url_from(lines, r"calibration dashboard (http://\S+)", proc)
        assert any("dask: 1 workers, dashboard" in line for line in lines)  # printed beside
        browser.get(url)
        seen = []

        def advanced():
            text = _text(browser, '[data-field="parts"]')
            m = re.match(r"(\d+) / (\d+)", text)
            if m and (not seen or int(m.group(1)) != seen[-1]):
                seen.append(int(m.group(1)))
            return len([s for s in seen if 0 < s < 48]) >= 2

        # generous: on a fresh machine the run may first compile numba kernels (~1 min)
        _wait_for(advanced, 300, f"progress did not advance (saw {seen}):\n" + "".join(lines),
                  interval=0.2)
        assert seen == sorted(seen)
        link = drv_attr(browser, 'a[data-field="dask"]', "href")
        assert link.startswith("http://127.0.0.1:"), link
        assert proc.wait(timeout=300) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=20)
    final = read_progress(str(out / "progress.npz"))
    assert final.record.state == "done" and final.parts_done == 48
    assert final.sums == ShearSums.open(str(out / "sums.nc"))


def test_cut_store_saves_and_reloads_its_sums(finished_run, tmp_path):
    """Saved cuts come back computed (from cuts.nc) for the same run, recomputed for another."""
    from mcalflow.dashboard.cuts import ClientProvider, CutStore

    out = str(tmp_path / "run")
    shutil.copytree(finished_run, out)
    for name in ("cuts.json", "cuts.nc"):
        if os.path.exists(os.path.join(out, name)):
            os.remove(os.path.join(out, name))

    def summarize(out_dir, cuts, client=None):
        with dask.config.set(scheduler="synchronous"):
            return summarize_catalog(out_dir, cuts)

    store = CutStore(out, ClientProvider(client=object()), summarize=summarize)
    with pytest.raises(CutError, match="already in the table"):
        store.check("flags == 0", taken=list(CUTS))
    labels = store.check(" s2n > 12 & flags == 0") + store.check("T_ratio > 1.3")
    store.add(labels, run_done=True)
    _wait_for(lambda: all(e.state == "done" for e in store.entries()), 30, "not computed")
    store.save()
    store.close()
    again = CutStore(out, ClientProvider(client=object()), summarize=summarize)
    assert [e.cut for e in again.entries()] == labels
    for before, after in zip(store.entries(), again.entries(), strict=True):
        assert after.state == "done" and after.saved and after.sums == before.sums
    with open(os.path.join(out, "run.json"), "a") as fh:
        fh.write(" ")  # another run in the directory: the cached sums are not used
    assert {e.state for e in CutStore(out, ClientProvider(client=object())).entries()} == {
        "waiting"}


"""One error hierarchy: every user error is a McalflowError, pickles, and is one CLI line."""

from __future__ import annotations

import inspect
import pickle
import subprocess
import sys

import pytest

import mcalflow.errors as E
from mcalflow.cli import main
from mcalflow.pipeline.cluster import dask_client

ERRORS = [obj for _, obj in inspect.getmembers(E, inspect.isclass)
          if issubclass(obj, E.McalflowError)]


def _example(cls):
    """An instance of ``cls`` made with its own constructor's arguments."""
    if cls is E.CutError:
        return cls("unknown column 'sn'", "sn > 10", token="sn", allowed=["s2n", "T"])
    if cls is E.SchedulerUnreachableError:
        return cls("tcp://127.0.0.1:1", "connection refused")
    if issubclass(cls, E.McalflowValueError):
        return cls("step must be in (0, 0.5)", 0.7, "(0, 0.5)")
    return cls(f"something about {cls.__name__}")


def test_every_error_is_a_mcalflow_error_and_a_builtin_one():
    assert len(ERRORS) >= 15
    for cls in ERRORS:
        assert issubclass(cls, E.McalflowError)
        if cls is not E.McalflowError and cls is not E.ClusterError:
            assert issubclass(cls, ValueError | OSError | RuntimeError), cls


@pytest.mark.parametrize("cls", ERRORS, ids=lambda c: c.__name__)
def test_every_error_pickles_with_its_attributes(cls):
    err = _example(cls)
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is cls
    assert str(back) == str(err) and back.args == err.args
    assert vars(back) == vars(err)


def test_value_errors_carry_the_value_and_what_is_allowed():
    err = E.McalflowValueError("unknown engine", "fft", ["galsim", "fourier"])
    assert (err.value, err.allowed) == ("fft", ["galsim", "fourier"])
    assert str(err) == "unknown engine (got 'fft'; allowed ['galsim', 'fourier'])"
    with pytest.raises(E.McalflowValueError, match="unknown engine") as info:
        from mcalflow.config import MetacalConfig

        MetacalConfig(engine="fft")
    assert info.value.value == "fft" and "fourier" in info.value.allowed


def _raise_cut_error():
    from mcalflow.stats.cuts import check_cuts

    check_cuts(["sn > 10"])


def test_a_cut_error_raised_on_a_worker_arrives_whole():
    with dask_client(workers=1, quiet=True) as client:
        future = client.submit(_raise_cut_error)
        with pytest.raises(E.CutError) as info:
            future.result()
    assert info.value.cut == "sn > 10"


def test_the_cli_prints_one_line_for_any_mcalflow_error(tmp_path, capsys):
    bad = tmp_path / "run.yaml"
    bad.write_text("engine: [unclosed\n")
    assert main(["run", str(tmp_path / "x.fits"), "--out", str(tmp_path / "o"),
                 "--config", str(bad), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not valid YAML" in err


def test_flags_and_stamps_import_without_numba():
    code = ("import sys, mcalflow.flags, mcalflow.stamps, mcalflow.errors; "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"

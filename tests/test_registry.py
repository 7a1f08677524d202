"""The registries of kernels, estimators and engines, and the contracts they dispatch to."""

from __future__ import annotations

import argparse
import inspect
import pickle

import numpy as np
import pytest

from mcalflow import config as C
from mcalflow.errors import McalflowValueError
from mcalflow.measure.result import RESULT_DTYPE, RESULT_KEYS, as_dict, new_result
from mcalflow.metacal.engine import Engine
from mcalflow.registry import ENGINES, ESTIMATORS, KERNELS, Registry

FAMILIES = {"kernel": KERNELS, "estimator": ESTIMATORS, "engine": ENGINES}


def test_names_and_config_aliases():
    assert KERNELS.names == ("fitgauss", "symmetrize", "gauss")
    assert ESTIMATORS.names == ("am", "wmom", "gauss")
    assert ENGINES.names == ("galsim", "fourier")
    # the config module's names are the registries (tests and deploy import them there)
    assert C.KERNELS is KERNELS and C.ESTIMATORS is ESTIMATORS and C.ENGINES is ENGINES
    assert list(KERNELS) == list(KERNELS.names) and "am" in ESTIMATORS and len(ENGINES) == 2


@pytest.mark.parametrize("family", FAMILIES)
def test_every_entry_loads(family):
    reg = FAMILIES[family]
    for name in reg:
        assert callable(reg.load(name)), name
        assert reg[name].summary


@pytest.mark.parametrize("family", FAMILIES)
def test_config_validation_reads_the_registry(family):
    with pytest.raises(McalflowValueError, match=f"unknown {family}") as err:
        C.MetacalConfig(**{family: "nope"})
    assert err.value.value == "nope"
    assert err.value.allowed == list(FAMILIES[family].names)
    again = pickle.loads(pickle.dumps(err.value))
    assert (again.value, again.allowed) == (err.value.value, err.value.allowed)
    for name in FAMILIES[family]:
        assert getattr(C.MetacalConfig(**{family: name}), family) == name


def test_load_rejects_unknown_names():
    reg = Registry("thing", ())
    with pytest.raises(McalflowValueError, match="unknown thing"):
        reg.load("x")
    with pytest.raises(McalflowValueError):
        ENGINES.check(["fourier"])


@pytest.mark.parametrize("module", ["mcalflow.pipeline.cli", "mcalflow.pipeline.validate"])
def test_cli_engine_choices_are_the_registry(module):
    import importlib

    parser = argparse.ArgumentParser()
    importlib.import_module(module).register(parser.add_subparsers())
    engine_choices = [a.choices for sub in _subparsers(parser) for a in sub._actions
                      if "--engine" in a.option_strings]
    assert engine_choices and all(tuple(c) == ENGINES.names for c in engine_choices)


def _subparsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield sub
                yield from _subparsers(sub)


def test_engines_share_the_contract():
    want = [p for p in inspect.signature(Engine.__call__).parameters if p != "self"]
    for name in ENGINES:
        assert list(inspect.signature(ENGINES.load(name)).parameters) == want, name


def test_result_record():
    res = new_result(3)
    assert res.dtype == RESULT_DTYPE and RESULT_KEYS == RESULT_DTYPE.names
    d = as_dict(res)
    assert tuple(d) == RESULT_KEYS
    assert d["flags"].dtype == np.int64 and np.all(d["flags"] == 0)
    assert all(np.isnan(d[k]).all() and d[k].flags.c_contiguous for k in RESULT_KEYS[1:])

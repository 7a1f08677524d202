"""Cut expressions: whitelist parsing, per-type binding, column lists."""

import numpy as np
import pytest

from mcalflow.config import TYPES
from mcalflow.stats.cuts import CutError, cut_columns, parse_cut, parse_cuts


@pytest.fixture
def table():
    rng = np.random.default_rng(0)
    n = 200
    out = {"psf_T": rng.uniform(0.2, 1.0, n), "mfrac": rng.uniform(0, 0.2, n)}
    for t in TYPES:
        out[f"s2n_{t}"] = rng.uniform(0, 40, n)
        out[f"T_ratio_{t}"] = rng.uniform(0, 2, n)
        out[f"flags_{t}"] = rng.integers(0, 8, n)
    out["s2n_1p"][:5] = np.nan
    return out


def test_binds_per_type_quantities(table):
    cut = parse_cut("s2n > 10 & T_ratio > 0.5 & flags == 0")
    for t in TYPES:
        want = (table[f"s2n_{t}"] > 10) & (table[f"T_ratio_{t}"] > 0.5) & (table[f"flags_{t}"] == 0)
        np.testing.assert_array_equal(cut.evaluate(table, t), want)


def test_object_columns_chained_or_not_and_bits(table):
    cut = parse_cut("0.3 < psf_T <= 0.8 | ~(mfrac < 0.1) & (flags & 4) == 0")
    t = "2m"
    want = ((table["psf_T"] > 0.3) & (table["psf_T"] <= 0.8)) | (
        ~(table["mfrac"] < 0.1) & ((table["flags_2m"] & 4) == 0)
    )
    np.testing.assert_array_equal(cut.evaluate(table, t), want)
    np.testing.assert_array_equal(
        parse_cut("s2n > -1 & -s2n < 1").evaluate(table, "noshear"),
        (table["s2n_noshear"] > -1) & (-table["s2n_noshear"] < 1),
    )


def test_nan_fails_comparisons(table):
    mask = parse_cut("s2n > 0").evaluate(table, "1p")
    assert not mask[:5].any()


@pytest.mark.parametrize("expr", [None, "", "  ", "all", "ALL"])
def test_no_cut(expr, table):
    cut = parse_cut(expr)
    assert cut.is_all and cut.label == "all"
    assert cut.evaluate(table, "noshear").all()
    assert cut_columns(expr) == []


@pytest.mark.parametrize(
    "expr, token",
    [
        ("__import__('os')", "__import__('os')"),
        ("s2n.real > 1", "s2n.real"),
        ("abs(s2n) > 1", "abs(s2n)"),
        ("(lambda: 1)() > 0", "(lambda: 1)()"),
        ("lambda: 1", "lambda: 1"),
        ("s2n[0] > 1", "s2n[0]"),
        ("s2n > 'a'", "'a'"),
        ("s2n > b'a'", "b'a'"),
        ("s2n + 1 > 2", "s2n + 1"),
        ("s2n in 3", "s2n in 3"),
        ("s2n is 3", "s2n is 3"),
        ("[s2n] > 1", "[s2n]"),
        ("(x := 3) > 1", "x := 3"),
        ("s2n > 1 if T else 0", "s2n > 1 if T else 0"),
    ],
)
def test_rejects_unsafe(expr, token):
    with pytest.raises(CutError) as info:
        parse_cut(expr)
    assert info.value.token == token
    assert repr(token) in str(info.value)


@pytest.mark.parametrize("expr, token", [("s2n > ", ">"), ("s2n $ 3", "$"), ("s2n > 10 &", "&")])
def test_syntax_errors_name_token(expr, token):
    with pytest.raises(CutError) as info:
        parse_cut(expr)
    assert info.value.token == token
    assert isinstance(info.value, ValueError)


def test_unknown_name_lists_allowed(table):
    with pytest.raises(CutError) as info:
        parse_cut("snr > 10").evaluate(table, "noshear")
    msg = str(info.value)
    assert "'snr'" in msg and "s2n" in msg and "psf_T" in msg
    assert info.value.token == "snr"
    assert "T_ratio" in info.value.allowed


def test_non_boolean_cut(table):
    with pytest.raises(CutError, match="boolean"):
        parse_cut("s2n").evaluate(table, "noshear")
    with pytest.raises(CutError, match="boolean or integer"):
        parse_cut("s2n & 1").evaluate(table, "noshear")


def test_columns_needed():
    cols = cut_columns(["s2n > 10 & psf_T < 1", "flags == 0"])
    assert cols == sorted({f"s2n_{t}" for t in TYPES} | {f"flags_{t}" for t in TYPES} | {"psf_T"})
    assert parse_cut("T_ratio > 0.5").columns(("noshear",)) == ["T_ratio_noshear"]


def test_duplicate_and_type_errors():
    with pytest.raises(CutError, match="duplicate"):
        parse_cuts(["s2n > 1", "s2n > 1"])
    with pytest.raises(CutError):
        parse_cut(3)

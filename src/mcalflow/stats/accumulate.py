"""The summation kernel of ShearSums: one pass of bincounts over a table's rows.

Bins are ``half * npatch + patch``; the result holds, for every sum variable, its
dims and a ``[bin, ...]`` array (see :mod:`mcalflow.stats.sums` for the meaning).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mcalflow.config import TYPES
from mcalflow.stats.cuts import Cut

TYPE_VARS = ("n", "nobj", "w2", "n_resp")
COMP_VARS = ("e_sel", "ee_sel", "e_resp")
_ASSOC_VARS = ("assoc_rwx", "assoc_rw", "assoc_wx", "assoc_w")


def accumulate(
    cols,
    cutlist: list[Cut],
    index: np.ndarray,
    nbin: int,
    w: np.ndarray,
    step: float,
    assoc: Sequence[str] = (),
) -> dict[str, tuple[tuple[str, ...], np.ndarray]]:
    """All ShearSums variables of one table.

    Parameters
    ----------
    cols : Columns
        The table.
    cutlist : list of Cut
        Parsed cuts.
    index : ndarray of intp
        Bin of every row, in ``[0, nbin)``.
    nbin : int
        Number of bins.
    w : ndarray
        Per-row weight (non-finite weights exclude the row).
    step : float
        Metacal step (for the per-object response of associated columns).
    assoc : sequence of str
        Associated columns.

    Returns
    -------
    dict
        ``name -> (dims, array)`` with a leading ``patch`` (bin) axis.
    """
    nrows = len(index)

    def total(x):
        return np.bincount(index, weights=x, minlength=nbin)[:nbin]

    finite_w = np.isfinite(w)
    shapes = {}
    for t in TYPES:
        e1 = np.asarray(cols[f"e1_{t}"], dtype=np.float64)
        e2 = np.asarray(cols[f"e2_{t}"], dtype=np.float64)
        ok = finite_w & np.isfinite(e1) & np.isfinite(e2)
        wt = np.where(ok, w, 0.0)
        # where(), not multiplication: NaN * 0 is NaN
        shapes[t] = (ok, wt, np.where(ok, w * e1, 0.0), np.where(ok, w * e2, 0.0))
    ok_ns, w_ns, we1_ns, we2_ns = shapes["noshear"]
    w2_ns = np.where(ok_ns, w * w, 0.0)
    wee1_ns = we1_ns * np.where(ok_ns, cols["e1_noshear"], 0.0)
    wee2_ns = we2_ns * np.where(ok_ns, cols["e2_noshear"], 0.0)
    ok_ns_f = ok_ns.astype(np.float64)

    nc, nt = len(cutlist), len(TYPES)
    tv = {v: np.zeros((nbin, nc, nt)) for v in TYPE_VARS}
    cv = {v: np.zeros((nbin, nc, nt, 2)) for v in COMP_VARS}
    # selection sums share their summands across types, only the masks differ:
    # bin by (patch, 5-bit code of the type masks) once, then add the codes with
    # bit t set -- one bincount per quantity instead of one per quantity and type
    ncode = 1 << nt
    has_bit = (np.arange(ncode)[:, None] >> np.arange(nt)[None, :]) & 1  # [code, type]
    sel_q = {"n": w_ns, "nobj": ok_ns_f, "w2": w2_ns}
    sel_c = {"e_sel": (we1_ns, we2_ns), "ee_sel": (wee1_ns, wee2_ns)}
    masks_ns = []
    for ic, cut in enumerate(cutlist):
        masks = {t: None if cut.is_all else cut.evaluate(cols, t) for t in TYPES}
        mns = masks["noshear"]
        masks_ns.append(mns)
        code = np.full(nrows, ncode - 1, dtype=np.intp)
        if not cut.is_all:
            code[:] = 0
            for it, t in enumerate(TYPES):
                code |= masks[t].astype(np.intp) << it
        key = index * ncode + code

        def by_type(x, key=key):
            b = np.bincount(key, weights=x, minlength=nbin * ncode)[: nbin * ncode]
            return b.reshape(nbin, ncode) @ has_bit  # [bin, type]

        for v, x in sel_q.items():
            tv[v][:, ic] = by_type(x)
        for v, (x1, x2) in sel_c.items():
            cv[v][:, ic] = np.stack([by_type(x1), by_type(x2)], -1)
        # response sums: type t's shapes, all under the noshear mask
        key_ns = index * 2 + (1 if mns is None else mns)

        def passing(x, key_ns=key_ns):
            return np.bincount(key_ns, weights=x, minlength=2 * nbin)[1 : 2 * nbin : 2]

        for it, t in enumerate(TYPES):
            _, wt, we1, we2 = shapes[t]
            tv["n_resp"][:, ic, it] = passing(wt)
            cv["e_resp"][:, ic, it] = np.stack([passing(we1), passing(we2)], -1)

    data = {}
    for v, arr in tv.items():
        data[v] = (("patch", "cut", "type"), arr)
    for v, arr in cv.items():
        data[v] = (("patch", "cut", "type", "comp"), arr)
    if assoc:
        av = _assoc_sums(cols, list(assoc), w, masks_ns, shapes, step, total, nbin)
        for v, arr in av.items():
            data[v] = (("patch", "cut", "assoc"), arr)
    return data


def _assoc_sums(cols, assoc, w, masks_ns, shapes, step, total, nbin):
    """Sums for response-weighted means of associated columns (paper section 5)."""
    dg = 2.0 * step
    e = {t: (np.asarray(cols[f"e1_{t}"], float), np.asarray(cols[f"e2_{t}"], float)) for t in TYPES}
    rbar = 0.5 * ((e["1p"][0] - e["1m"][0]) + (e["2p"][1] - e["2m"][1])) / dg
    out = {v: np.zeros((nbin, len(masks_ns), len(assoc))) for v in _ASSOC_VARS}
    for ia, name in enumerate(assoc):
        x = np.asarray(cols[name], dtype=np.float64)
        ok = np.isfinite(x) & np.isfinite(w) & np.isfinite(rbar)
        wr = np.where(ok, w * rbar, 0.0)
        wx = np.where(ok, w * x, 0.0)
        wrx = np.where(ok, w * rbar * x, 0.0)
        wo = np.where(ok, w, 0.0)
        for ic, m in enumerate(masks_ns):
            for v, arr in zip(_ASSOC_VARS, (wrx, wr, wx, wo), strict=True):
                out[v][:, ic, ia] = total(arr if m is None else arr * m)
    return out

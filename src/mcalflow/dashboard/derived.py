"""Numbers the dashboard draws that are not in a table: per-patch values, m against S/N.

All from sums, O(patches) per cut: leave-one-out sums are ``total - patch_k``
(:func:`mcalflow.stats.estimate.leave_one_out`), so a patch whose removal moves the
shear (or m) far from the others stands out on the sky map.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from mcalflow.stats.bias import paired_mc
from mcalflow.stats.estimate import leave_one_out, shear_from_sums, sum_arrays
from mcalflow.stats.sums import ShearSums

_NS = 0  # index of noshear in mcalflow.config.TYPES
#: a cut that is an S/N threshold, optionally and-ed with more: "s2n > 10 & flags == 0"
SN_CUT = re.compile(r"^\s*s2n\s*>=?\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*(?:&\s*(.*\S))?\s*$")
#: thresholds of the S/N scan (the paper's figure runs from S/N > 7 to S/N > 19)
SN_SCAN = (7, 10, 13, 16, 19)


def patch_quantities(paired: bool) -> list[str]:
    """What the sky map can be coloured by."""
    base = ["N", "leave-one-out g1", "leave-one-out g2"]
    return base + ["leave-one-out m", "leave-one-out c1"] if paired else base


def patch_values(sums: ShearSums, cut: str, quantity: str, shear=None) -> dict[str, np.ndarray]:
    """Per-patch objects and one quantity for cut ``cut``.

    Parameters
    ----------
    sums : ShearSums
    cut : str
        A cut label of ``sums``.
    quantity : str
        One of :func:`patch_quantities`. ``leave-one-out g`` of a paired run is the plus
        half's; ``m`` and ``c1`` are the paired values without the patch.
    shear : (float, float), optional
        True shear of the plus half (paired runs).

    Returns
    -------
    dict
        ``patch``, ``N`` (objects passing the noshear cut, both halves) and ``value``
        (NaN for empty patches); ``total``, the value with every patch.
    """
    sub = sums.sel_cut(cut)
    arr = sum_arrays(sub)  # [half, patch, cut=1, type(, comp)]
    nobj = arr["nobj"][:, :, 0, _NS].sum(axis=0)
    out = {"patch": np.asarray(sub.patches), "N": nobj.astype(np.int64)}
    if quantity == "N":
        out["value"] = nobj.astype(np.float64)
        out["total"] = float(nobj.sum())
        return out
    parts = [leave_one_out(arr[v]) for v in ("n", "e_sel", "n_resp", "e_resp")]
    total = shear_from_sums(*(p[0] for p in parts), sums.step)
    loo = shear_from_sums(*(p[1] for p in parts), sums.step)
    g_tot, g_loo = total.g[:, 0], loo.g[:, :, 0]  # [half, comp], [half, patch, comp]
    if quantity in ("leave-one-out g1", "leave-one-out g2"):
        comp = int(quantity[-1]) - 1
        value, tot = g_loo[0, :, comp], g_tot[0, comp]
    elif quantity in ("leave-one-out m", "leave-one-out c1"):
        halves = [str(h) for h in sums.dataset["half"].values]
        ip, im = halves.index("plus"), halves.index("minus")
        gt = np.asarray(shear, dtype=np.float64)
        if quantity.endswith("m"):
            value = 0.5 * (g_loo[ip] - g_loo[im]) @ gt / (gt @ gt) - 1.0
            tot = 0.5 * (g_tot[ip] - g_tot[im]) @ gt / (gt @ gt) - 1.0
        else:
            value = 0.5 * (g_loo[ip, :, 0] + g_loo[im, :, 0])
            tot = 0.5 * (g_tot[ip, 0] + g_tot[im, 0])
    else:
        raise ValueError(f"unknown patch quantity {quantity!r}; allowed "
                         f"{patch_quantities(sums.has_half)}")
    out["value"] = np.where(nobj > 0, value, np.nan)
    out["total"] = float(tot)
    return out


@dataclass(frozen=True)
class SNPoint:
    """m at one S/N threshold."""

    threshold: float
    rest: str
    cut: str
    corrected: bool
    m: float
    m_err: float


def sn_points(sets: list[ShearSums], shear) -> list[SNPoint]:
    """m against the S/N threshold from every cut of the form ``s2n > X [& rest]``.

    Parameters
    ----------
    sets : list of ShearSums
        Paired sums (the run's, and those of cuts added on the page).
    shear : (float, float)
        True shear of the plus half.
    """
    points = []
    for sums in sets:
        if not sums.has_half:
            continue
        matches = {c: SN_CUT.match(c) for c in sums.cuts}
        chosen = [c for c, m in matches.items() if m]
        if not chosen:
            continue
        sub = sums.sel_cut(chosen)
        for corrected in (True, False):
            mc = paired_mc(sub, shear, correct_selection=corrected)
            for cut, row in mc.iterrows():
                match = matches[str(cut)]
                points.append(SNPoint(float(match.group(1)), match.group(2) or "", str(cut),
                                      corrected, float(row["m"]), float(row["m_err"])))
    return sorted(points, key=lambda p: (p.rest, p.corrected, p.threshold))


def sn_series(points: list[SNPoint]) -> list[SNPoint]:
    """The points of one family of cuts ``s2n > X & rest``: the rest with most thresholds
    (the S/N scan's ``flags == 0`` on a tie), so one curve compares like with like."""
    counts: dict[str, set] = {}
    for p in points:
        counts.setdefault(p.rest, set()).add(p.threshold)
    if not counts:
        return []
    best = max(counts, key=lambda r: (len(counts[r]), r == "flags == 0"))
    return [p for p in points if p.rest == best]


def scan_cuts(rest: str = "flags == 0") -> list[str]:
    """The cuts of the S/N scan: ``s2n > X & rest`` for X in :data:`SN_SCAN`."""
    rest = rest.strip()
    return [f"s2n > {t} & {rest}" if rest else f"s2n > {t}" for t in SN_SCAN]

"""Shear statistics as mergeable sums (DESIGN.md sections 1.3, 1.4 and 2).

- :mod:`~mcalflow.stats.cuts`: safe cut expressions evaluated per metacal type;
- :mod:`~mcalflow.stats.sums`: :class:`ShearSums`, plain sums over patches/cuts/types;
- :mod:`~mcalflow.stats.estimate`: <e>, R_gamma, R_S, gamma and jackknife errors;
- :mod:`~mcalflow.stats.bias`: paired m/c, the m/c fit and the nonlinearity fit;
- :mod:`~mcalflow.stats.response`: <R_a><R_b> and response-weighted means;
- :mod:`~mcalflow.stats.patches`: deterministic jackknife patches;
- :mod:`~mcalflow.stats.report`: flag counts and histograms as mergeable sums.
"""

from mcalflow.stats.bias import MCFit, NonlinearFit, fit_mc, fit_nonlinear, paired_mc
from mcalflow.stats.cuts import Cut, CutError, cut_columns, parse_cut, parse_cuts
from mcalflow.stats.estimate import estimate, format_table
from mcalflow.stats.patches import (
    assign_patches,
    fit_patch_centers,
    patches_from_groups,
)
from mcalflow.stats.response import response_weighted_mean, two_point_response
from mcalflow.stats.sums import DEFAULT_CUTS, ShearSums, required_columns

__all__ = [
    "DEFAULT_CUTS",
    "Cut",
    "CutError",
    "MCFit",
    "NonlinearFit",
    "ShearSums",
    "assign_patches",
    "cut_columns",
    "estimate",
    "fit_mc",
    "fit_nonlinear",
    "fit_patch_centers",
    "format_table",
    "paired_mc",
    "parse_cut",
    "parse_cuts",
    "patches_from_groups",
    "required_columns",
    "response_weighted_mean",
    "two_point_response",
]

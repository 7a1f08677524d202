"""The paper's Fig. 2 (example stamps) and Fig. 3 (S/N distribution) for these sims."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # not pyplot: the process's backend is left alone

from mcalflow.sims.config import SimConfig
from mcalflow.sims.design import Member
from mcalflow.sims.preselect import measured_s2n
from mcalflow.sims.render import draw_object, render_noiseless, render_range
from mcalflow.stamps import pixel_jacobian


def s2n_sample(n: int = 3000, seed: int = 1, chunk: int = 500) -> dict[str, np.ndarray]:
    """Model S/N of the noiseless renderings and admom S/N of the noisy BDK images."""
    cfg = SimConfig(kind="bdk", n=n, seed=seed)
    model, measured, flags = [], [], []
    jac = pixel_jacobian(cfg.scale)
    for start in range(0, n, chunk):
        _, out = render_range(cfg, start, min(start + chunk, n))
        a = out["sim"]
        s, f = measured_s2n(a.image, a.weight, np.broadcast_to(jac, (len(a.row0), 2, 2)),
                            a.row0, a.col0)
        model.append(a.model_s2n)
        measured.append(s)
        flags.append(f)
    return {"model": np.concatenate(model), "admom": np.concatenate(measured),
            "flags": np.concatenate(flags)}


def plot_examples(path: Path, seed: int = 2, ncol: int = 6) -> Path:
    """Fig. 2: BDK and RG example stamps, noiseless and at the default noise level."""
    rows = []
    for kind in ("bdk", "rg"):
        cfg = SimConfig(kind=kind, n=ncol, seed=seed, shear=(0.0, 0.0))
        _, out = render_range(cfg, 0, ncol)
        clean = [render_noiseless(cfg, draw_object(cfg, i), Member("sim")) for i in range(ncol)]
        rows.append((f"{kind.upper()} noiseless", clean))
        rows.append((f"{kind.upper()} with noise", list(out["sim"].image)))
    fig = Figure(figsize=(1.6 * ncol, 1.75 * len(rows)))
    axes = fig.subplots(len(rows), ncol)
    for r, (label, images) in enumerate(rows):
        for c, img in enumerate(images):
            ax = axes[r, c]
            ax.imshow(np.arcsinh(img / 2.0), origin="lower", cmap="gray_r")
            ax.set_xticks([])
            ax.set_yticks([])
        axes[r, 0].set_ylabel(label, fontsize=7)
    fig.suptitle("mcalflow sims: BDK and RG examples (48x48, 0.263\"/pixel)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_s2n(path: Path, sample: dict[str, np.ndarray]) -> Path:
    """Fig. 3: histogram of S/N for the default BDK sim."""
    bins = np.logspace(0, 3, 61)
    fig = Figure(figsize=(5, 3.5))
    ax = fig.subplots()
    ok = sample["flags"] == 0
    ax.hist(sample["admom"][ok], bins=bins, histtype="step", lw=1.5,
            label=f"admom S/N, noisy ({ok.mean():.0%} measured)")
    ax.hist(sample["model"], bins=bins, histtype="step", lw=1.0, ls="--",
            label="model S/N of noiseless image")
    ax.set_xscale("log")
    ax.set_xlabel("S/N")
    ax.set_ylabel("objects")
    med = np.median(sample["admom"][ok])
    ax.set_title(f"BDK, n={len(ok)}, median admom S/N {med:.1f}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def s2n_summary(values: np.ndarray) -> dict[str, float]:
    """Median and the fractions below 10 and above 100."""
    v = values[np.isfinite(values)]
    return {"median": float(np.median(v)), "frac_lt_10": float((v < 10).mean()),
            "frac_gt_100": float((v > 100).mean())}


def make_figures(out: str | Path = "docs", n: int = 3000, seed: int = 1) -> list[Path]:
    """Write ``sims_examples.png`` and ``sims_s2n.png`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sample = s2n_sample(n, seed)
    ok = sample["flags"] == 0
    for name, v in (("admom", sample["admom"][ok]), ("model", sample["model"])):
        print(name, s2n_summary(v))
    return [plot_examples(out / "sims_examples.png"), plot_s2n(out / "sims_s2n.png", sample)]

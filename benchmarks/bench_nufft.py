"""finufft as the k-space gather: the cost of a type-2 NUFFT for the Fourier engine's job.

The engine evaluates the transforms of each object's image, noise and PSF at the four
sheared point sets ``q = M^T k`` of the output half plane (65 x 33 points each for a 51x51
stamp), with a 2x-padded FFT and a 6-tap kernel (``metacal_spectra``). A NUFFT library does
the same job: a type-2 transform (uniform modes -> nonuniform points). This times finufft
(PyPI ``finufft``, not a dependency of mcalflow: install it anywhere and pass
``--site``) on that job, one core, single precision, per object ``setpts`` (every object
has its own Jacobian) and ``execute`` with the three arrays, against the accuracy it
reaches (checked against a direct DTFT at 200 points), for a few tolerances and
upsampling factors::

    pip install --target /tmp/finufft-pkg finufft
    python benchmarks/bench_nufft.py --site /tmp/finufft-pkg

Compare with the engine's "k-space kernel (gathers)" step of ``bench_engine.py`` (which
also deconvolves, reconvolves and centres).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

STAMP = 51
NOUT = 64


def point_sets(i: int, angle_deg: float = 30.0, step: float = 0.01) -> tuple[np.ndarray, ...]:
    """The four sheared sets (1p, 1m, 2p, 2m) of object ``i`` on [-pi, pi): a rotated WCS
    with a small per-object jitter, as the realistic rows of bench_engine."""
    k = np.arange(-NOUT // 2, NOUT // 2 + 1) * 2 * np.pi / NOUT
    kx, ky = np.meshgrid(k[NOUT // 2:], k, indexing="xy")
    ang = np.deg2rad(angle_deg) + 1e-3 * i
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    out = []
    for g1, g2 in ((step, 0), (-step, 0), (0, step), (0, -step)):
        m = rot @ np.array([[1 + g1, g2], [g2, 1 - g1]])
        out.append(m @ np.vstack([kx.ravel(), ky.ravel()]))
    q = np.mod(np.hstack(out) + np.pi, 2 * np.pi) - np.pi
    return q[0].astype(np.float32), q[1].astype(np.float32)


def max_error(x, y, got, modes) -> float:
    """Largest error at 200 points against a direct DTFT, relative to the largest value."""
    sel = np.linspace(0, len(x) - 1, 200).astype(int)
    m = np.arange(STAMP) - STAMP // 2
    best = np.inf
    for sign in (1, -1):  # finufft's sign and axis conventions: take the matching one
        for a, b in ((x, y), (y, x)):
            e = np.exp(sign * 1j * (np.outer(a[sel], m)[:, :, None]
                                    + np.outer(b[sel], m)[:, None, :]))
            ref = np.einsum("pyx,yx->p", e, modes.astype(np.complex128))
            best = min(best, np.max(np.abs(got[sel] - ref)) / np.max(np.abs(ref)))
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--site", default=None, help="directory holding the finufft package")
    p.add_argument("--n", type=int, default=200, help="objects")
    args = p.parse_args()
    if args.site:
        sys.path.append(args.site)
    try:
        import finufft
    except ImportError:
        print("finufft is not importable (pip install --target DIR finufft; --site DIR): "
              "skipped")
        return
    rng = np.random.default_rng(0)
    points = [point_sets(i) for i in range(args.n)]
    arrays = rng.normal(size=(args.n, 3, STAMP, STAMP)).astype(np.complex64)
    npts = len(points[0][0])
    print(f"# finufft {finufft.__version__}: type 2, {STAMP}x{STAMP} modes, 3 arrays (image, "
          f"noise, PSF), {npts} points per object, complex64, 1 thread, {args.n} objects")
    print(f"{'eps':>7s} {'upsampfac':>9s} {'setpts ms':>10s} {'execute ms':>11s} "
          f"{'total ms/object':>16s} {'max rel. error':>15s}")
    for eps, up in ((1e-3, 1.25), (1e-4, 2.0), (1e-5, 2.0)):
        plan = finufft.Plan(2, (STAMP, STAMP), n_trans=3, eps=eps, dtype="complex64",
                            nthreads=1, upsampfac=up)
        t_set = t_exec = 0.0
        for i in range(args.n):
            t0 = time.process_time()
            plan.setpts(*points[i])
            t1 = time.process_time()
            got = plan.execute(arrays[i])
            t_exec += time.process_time() - t1
            t_set += t1 - t0
        err = max_error(*points[-1], got[0], arrays[-1, 0])
        n = args.n
        print(f"{eps:7.0e} {up:9.2f} {1e3 * t_set / n:10.3f} {1e3 * t_exec / n:11.3f} "
              f"{1e3 * (t_set + t_exec) / n:16.3f} {err:15.1e}")


if __name__ == "__main__":
    main()

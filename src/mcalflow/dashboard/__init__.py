"""The calibration dashboard: a run's science while it measures, and new cuts after.

``mcalflow dashboard DIR`` serves a page for a run directory (finished, or being
written); ``mcalflow run ... --dashboard`` serves the same page from the run's driver.
Everything on it comes from sums (``DIR/progress.npz``, ``DIR/sums.nc``), never from
catalog rows; cuts typed on the page are computed by the distributed summarize.

Modules: :mod:`~mcalflow.dashboard.data` (reading a run directory),
:mod:`~mcalflow.dashboard.tables` (HTML tables), :mod:`~mcalflow.dashboard.derived`
(per-patch values, m against S/N), :mod:`~mcalflow.dashboard.figures` (Bokeh),
:mod:`~mcalflow.dashboard.cuts` (cuts added on the page), :mod:`~mcalflow.dashboard.app`
(the Panel page), :mod:`~mcalflow.dashboard.server` and :mod:`~mcalflow.dashboard.cli`.
Only ``app``, ``figures`` and ``server`` need Panel/Bokeh; nothing here is imported by
``mcalflow run`` without ``--dashboard``.
"""

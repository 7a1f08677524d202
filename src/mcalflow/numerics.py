"""The version of the numbers a measurement gives: :data:`NUMERICS_VERSION`.

A module of its own, without the measuring code's imports (numba and the kernels, ~0.25
s), so that the driver of a run stamps and checks catalog parts without loading them.
"""

#: Version of the numbers :func:`mcalflow.measure_batch` gives for a given input and
#: configuration. Bump it with any change that moves them, however little (engine,
#: estimators, flags, defaults): it is part of every catalog part's identity and of
#: ``run.json``, so a run is never resumed, or summarized, with parts measured by two
#: versions.
NUMERICS_VERSION = 10  # 6 was a reverted degree-7 kernel (0f74439): not reused; 10: cold
# starts for the sheared types again (the warm start biased the selection at low S/N)

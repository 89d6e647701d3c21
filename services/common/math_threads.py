"""One worker thread for the math libraries (numpy's OpenBLAS, OpenMP in open3d) per process.

Their default is one worker per core, and a worker spins for a while after every call it took
part in before it sleeps. Swerve's arrays are small (a 6×6 Jacobian, a few thousand points), so
the workers do not speed anything up, but they take the CPU the rest of the cell needs: a plan
used twice its own CPU time in the planner's process (the spinning worker), and in the 2-core
cell the avoiding plans took 16-45 ms instead of 12-24 (BENCHMARKS.md, reaction latency).
Every Swerve process (the services, ``swerve`` and the test run, which share the machine with
the cell) therefore limits them at start; ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` set in
the environment still win.
"""

from __future__ import annotations

import os

import threadpoolctl

#: Worker threads per math library unless the environment says otherwise.
DEFAULT_THREADS = 1

#: The environment variable each library reads at load, by threadpoolctl's name for its API.
THREAD_VARIABLES = {"blas": "OPENBLAS_NUM_THREADS", "openmp": "OMP_NUM_THREADS"}


def limit_math_threads() -> dict[str, int]:
    """Limit the loaded math libraries' worker threads, and any this process starts later or
    spawns (they read the environment variables, set here when missing).

    Returns
    -------
    dict
        Threads per API, e.g. ``{"blas": 1, "openmp": 1}``.

    Raises
    ------
    ValueError
        A variable that is set but not a whole number >= 1.
    """
    limits = {}
    for api, variable in THREAD_VARIABLES.items():
        text = os.environ.setdefault(variable, str(DEFAULT_THREADS))
        try:
            threads = int(text)
        except ValueError:
            threads = 0
        if threads < 1:
            raise ValueError(f"{variable}: expected a whole number of threads >= 1, got {text!r}")
        threadpoolctl.threadpool_limits(threads, user_api=api)
        limits[api] = threads
    return limits

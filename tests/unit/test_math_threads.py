"""limit_math_threads: one math-library worker per process unless the environment says otherwise."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from services.common.math_threads import THREAD_VARIABLES, limit_math_threads
from tests.conftest import REPO_ROOT

# Imports numpy first (its OpenBLAS then starts with one worker per core), then limits, and
# reports the threads each loaded library uses and what a spawned child would read.
PROBE = """
import json, os
import numpy, threadpoolctl
from services.common.math_threads import limit_math_threads
limits = limit_math_threads()
blas = [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
print(json.dumps({"limits": limits, "blas": blas,
                  "env": {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}}))
"""


def probe(**environment: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES.values()}
    env.update(environment)
    done = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_loaded_blas_limited_to_one_thread_and_children_told():
    seen = probe()
    assert seen["limits"] == {"blas": 1, "openmp": 1}
    assert seen["blas"] and all(n == 1 for n in seen["blas"])
    assert seen["env"] == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def test_environment_wins():
    seen = probe(OPENBLAS_NUM_THREADS="2")
    assert seen["limits"] == {"blas": 2, "openmp": 1}
    assert all(n == 2 for n in seen["blas"])


@pytest.mark.parametrize("text", ["0", "two", ""])
def test_bad_thread_count_is_a_clear_error(monkeypatch, text):
    monkeypatch.setenv("OMP_NUM_THREADS", text)
    with pytest.raises(ValueError, match=f"OMP_NUM_THREADS: expected a whole number of threads >= 1, got {text!r}"):
        limit_math_threads()


def test_service_with_a_bad_thread_count_exits_with_the_reason():
    env = {**os.environ, "OMP_NUM_THREADS": "many"}
    done = subprocess.run([sys.executable, "-m", "services.planner"], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "OMP_NUM_THREADS: expected a whole number of threads >= 1, got 'many'" in done.stderr

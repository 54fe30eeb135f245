"""Benchmarks' "one core": affinity and BLAS thread pools are limited inside pinned_to_core, restored after."""

import os

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from lmpc.io import pinned_to_core


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_pinning_limits_affinity_and_blas_threads_and_restores_them():
    np.linalg.solve(np.eye(3), np.ones(3))          # BLAS loaded
    before_aff = os.sched_getaffinity(0)
    before = [p["num_threads"] for p in threadpool_info()]
    with pinned_to_core(sorted(before_aff)[0]):
        assert len(os.sched_getaffinity(0)) == 1
        assert all(p["num_threads"] == 1 for p in threadpool_info())
    assert os.sched_getaffinity(0) == before_aff
    assert [p["num_threads"] for p in threadpool_info()] == before

"""Shared test set-up: float64 torch, single BLAS thread, no display, no compiling unless a test asks."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# codegen = "auto" runs the interpreter here (lmpcc.control.codegen): the suite builds dozens of NLP
# structures, and compiling each (minutes for an IPOPT horizon) would dominate it; the tests of compiled
# derivatives set codegen=True and are marked needs_cc
os.environ.setdefault("LMPCC_CODEGEN", "off")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_runtest_setup(item):
    """``@pytest.mark.needs_cc``: the test compiles C (``--codegen``). Without the compiler it is skipped, except
    where ``LMPCC_REQUIRE_CC`` is set (CI): there a missing compiler is a failure, not a silent skip."""
    import shutil

    import pytest

    if item.get_closest_marker("needs_cc") is None:
        return
    cc = os.environ.get("CC", "cc")  # the compiler lmpcc.control.codegen calls
    if shutil.which(cc) is None:
        if os.environ.get("LMPCC_REQUIRE_CC"):
            pytest.fail(f"the C compiler {cc!r} is missing and LMPCC_REQUIRE_CC is set")
        pytest.skip(f"codegen compiles: no C compiler {cc!r} here")

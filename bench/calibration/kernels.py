"""The compiled kernels of the population searches, or None (issue 20, item 6).

``_kernels.pxi`` (Cython) is built at install (``setup.py``) for any CPU and, on x86-64,
again with AVX2; this picks the AVX2 build where the CPU has it and numpy uses it (numpy's
own dispatch, so ``NPY_DISABLE_CPU_FEATURES=X86_V3`` selects the portable build too, as
``.ci/run`` does for the numerical tests).
Both builds give bit-identical results.  Where neither is built (a source tree without
``make install``), the searches run their numpy reference code, which gives the same
results to rounding.
"""

from __future__ import annotations

import importlib
from functools import cache
from types import ModuleType


@cache
def kernels() -> ModuleType | None:
    """The kernel module this process uses, imported once."""
    for name in (("avx2", "portable") if _has_avx2() else ("portable",)):
        try:
            return importlib.import_module(f"bench.calibration._kernels_{name}")
        except ImportError:
            continue
    return None


def _has_avx2() -> bool:
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # pragma: no cover - a numpy that moved it: be safe
        return False
    # numpy 2.4 groups features (X86_V3: AVX2, FMA, …), and NPY_DISABLE_CPU_FEATURES
    # switches a group off there while its members still read True
    return bool(__cpu_features__.get("X86_V3", __cpu_features__.get("AVX2")))

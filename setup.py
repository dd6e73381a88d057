"""The compiled kernels of the population searches (``bench/calibration/_kernels.pxi``).

Everything else is in pyproject.toml.  One Cython source, built twice: for any CPU the
compiler targets, and (on x86-64) with AVX2 for the vectoriser; ``kernels.py`` picks the
build the CPU runs.  Both without -ffast-math and with -ffp-contract=off, so they give
bit-identical results (``../docs/architecture.md``, *Compiled kernels*).
"""

import platform

from Cython.Build import cythonize
from setuptools import Extension, setup

FLAGS = ["-O3", "-ffp-contract=off"]
BUILDS = {"portable": []}
if platform.machine().lower() in ("x86_64", "amd64"):
    BUILDS["avx2"] = ["-mavx2"]

setup(ext_modules=cythonize(
    [Extension(f"bench.calibration._kernels_{name}", [f"bench/calibration/_kernels_{name}.pyx"],
               extra_compile_args=FLAGS + extra) for name, extra in BUILDS.items()],
    compiler_directives={"language_level": 3, "boundscheck": False, "wraparound": False,
                         "cdivision": True, "initializedcheck": False},
    quiet=True))

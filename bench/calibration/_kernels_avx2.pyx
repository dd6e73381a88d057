# The kernels (_kernels.pxi) built with AVX2 (x86-64 only); kernels.py picks a build.
include "_kernels.pxi"

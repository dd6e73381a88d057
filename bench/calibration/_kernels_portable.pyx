# The kernels (_kernels.pxi) built for any CPU the compiler targets; kernels.py picks a build.
include "_kernels.pxi"

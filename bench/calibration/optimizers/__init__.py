"""The paper's three population optimisers behind one interface."""

from bench.calibration.optimizers.base import OptimizerResult
from bench.calibration.optimizers.iso import ISOOptions, iso
from bench.calibration.optimizers.pso import PSOOptions, pso
from bench.calibration.optimizers.so import so

OPTIMIZERS = {"pso": pso, "so": so, "iso": iso}

__all__ = ["OPTIMIZERS", "ISOOptions", "OptimizerResult", "PSOOptions", "iso", "pso", "so"]

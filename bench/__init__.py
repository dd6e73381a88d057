"""magbench: MWD magnetometer calibration bench."""

__version__ = "0.1.0"

"""``magbench demo`` before the bench exists: every method on generated data, compared."""

from __future__ import annotations

from bench.geomag import LAB_LAT_DEG, LAB_LON_DEG, model_field
from reports.comparison import compare, format_table, noise_floor, uncalibrated_row
from sim_drivers.datasets import full_attitude, single_axis_sweep

METHODS = ("pso", "so", "iso", "lm", "auto")


def run_demo(seed: int = 0, iterations: int = 600) -> str:
    ref = model_field(LAB_LAT_DEG, LAB_LON_DEG)
    sets = {
        "full-attitude": full_attitude(1200, seed, field_uT=ref.total_uT, dip_deg=ref.dip_deg),
        "sweep+magnet": single_axis_sweep(1200, seed, field_uT=ref.total_uT,
                                          dip_deg=ref.dip_deg, magnet_moves=4),
    }
    rows = []
    for name, data in sets.items():
        rows.append(uncalibrated_row(name, data))
        rows += compare(name, data, METHODS, seed=seed, iterations=iterations)
    floors = {name: noise_floor(data) for name, data in sets.items()}
    head = (f"Reference field {ref.total_uT:.3f} µT, dip {ref.dip_deg:.2f}° ({ref.source})\n"
            "angle rms: azimuth error (full attitude) or heading error in the rotation plane "
            "(single-axis sweep) against the simulated truth\n")
    return head + format_table(rows, floors)

"""How far a sub that stores its calibration block as binary32 moves heading and field.

    .venv/bin/python benchmarks/cal_binary32.py [--run RUN --config F]

The block is the one ``magbench tool load`` would write (``drivers/sensor_calblock.py``):
a stored multi-position calibration (``--run``), or by default the inverse of the simulated
sub's true errors (``sim_drivers.physics.SensorErrors``).  Over a grid of attitudes in the
lab's field (inclination 5–175°, azimuth and toolface every 10°) the raw readings the sub
would give are corrected with the block's binary64 values and with the same values rounded
to binary32 (``CalBlock.as_binary32``), unquantised, and the largest differences printed:
per axis and in |B| (nT), in azimuth (°) and dip (°).  Targets: below half the wire's 1 nT
count, and 0.001° (a hundredth of a good survey tool's azimuth resolution).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.config import load_config  # noqa: E402
from bench.reference.survey import azimuth_deg, dip_deg  # noqa: E402
from drivers import sensor_calblock as cb  # noqa: E402
from sim_drivers.physics import SensorErrors  # noqa: E402


def the_block(run: str | None, config: Path | None) -> cb.CalBlock:
    if run is None:
        errors = SensorErrors()
        return cb.CalBlock(K=tuple(np.asarray(errors.K, float).reshape(9)),
                           b=tuple(errors.b), serial="SIM-000000", run_uid="simulated truth")
    from bench.app.tool_commands import block_from_run
    from bench.store import Store

    with Store.open(load_config(config).store.path) as store:
        return block_from_run(store, run)


def attitudes(field_uT: float, dip: float) -> tuple[np.ndarray, np.ndarray]:
    """(G, B) in sensor axes for every inclination, azimuth and toolface of the grid."""
    d = np.radians(dip)
    b_ned = field_uT * np.array([np.cos(d), 0.0, np.sin(d)])
    gs, bs = [], []
    for inc in np.radians(np.arange(5.0, 176.0, 10.0)):
        for az in np.radians(np.arange(0.0, 360.0, 10.0)):
            for tf in np.radians(np.arange(0.0, 360.0, 10.0)):
                # tool axis z along (inc, az); x, y turned by the toolface
                ca, sa, ci, si, ct, st = np.cos(az), np.sin(az), np.cos(inc), np.sin(inc), \
                    np.cos(tf), np.sin(tf)
                z = np.array([si * ca, si * sa, ci])
                x0 = np.array([ci * ca, ci * sa, -si])
                y0 = np.cross(z, x0)
                x, y = ct * x0 - st * y0, st * x0 + ct * y0
                R = np.vstack([x, y, z])  # NED → sensor
                gs.append(R @ np.array([0.0, 0.0, 9.80665]))
                bs.append(R @ b_ned)
    return np.array(gs), np.array(bs)


def corrected(block: cb.CalBlock, m: np.ndarray) -> np.ndarray:
    return (m - np.asarray(block.b)) @ np.asarray(block.K).reshape(3, 3).T


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a multi-position run in the configured store")
    parser.add_argument("--config", type=Path)
    args = parser.parse_args()
    block = the_block(args.run, args.config)
    ref = load_config(args.config).reference_field()
    G, B = attitudes(ref.total_uT, ref.dip_deg)
    K = np.asarray(block.K).reshape(3, 3)
    m = B @ np.linalg.inv(K).T + np.asarray(block.b)  # what the sub reads raw
    b64, b32 = corrected(block, m), corrected(block.as_binary32(), m)
    axis_nT = np.abs(b32 - b64).max() * 1e3
    field_nT = np.abs(np.linalg.norm(b32, axis=1) - np.linalg.norm(b64, axis=1)).max() * 1e3
    daz = np.abs((azimuth_deg(G, b32) - azimuth_deg(G, b64) + 180.0) % 360.0 - 180.0).max()
    ddip = np.abs(dip_deg(G, b32) - dip_deg(G, b64)).max()
    print(f"block of {block.run_uid}, field {ref.total_uT:.3f} µT, dip {ref.dip_deg:.2f}°, "
          f"{len(G)} attitudes; binary32 storage moves:")
    print(f"  B per axis ≤ {axis_nT:.4f} nT, |B| ≤ {field_nT:.4f} nT, azimuth ≤ {daz:.2e}°, "
          f"dip ≤ {ddip:.2e}°")
    target("cal_binary32_axis_nT", axis_nT, "<=", 0.5)
    target("cal_binary32_field_nT", field_nT, "<=", 0.5)
    target("cal_binary32_azimuth_deg", daz, "<=", 0.001)
    return 0


if __name__ == "__main__":
    sys.exit(main())

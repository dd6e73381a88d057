"""``magbench sim``: the simulated bench (Modbus turntable and serial sub) as a process of its
own, for the drivers, the console or a real client to talk to until Ctrl-C."""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.app import arguments as a
from bench.errors import Terminated, UserInputError


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench sim``."""
    sim = sub.add_parser("sim", help="run the simulated bench (Modbus turntable + serial sub)")
    sim.add_argument("--modbus-port", type=a.PORT, default=None, metavar="N",
                     help="TCP port of the turntable (default 5020; 0 picks a free one)")
    sim.add_argument("--speed", type=a.SPEED, default=None, metavar="X",
                     help="simulated seconds per wall second (default 1, or the scenario's)")
    sim.add_argument("--seed", type=a.SEED, default=None, metavar="N")
    sim.add_argument("--scenario", type=Path, metavar="FILE.toml",
                     help="true sensor errors, magnets, noise, mounting and faults")
    sim.add_argument("--rtu", action="store_true",
                     help="also serve the turntable over Modbus RTU on a serial device")
    sim.set_defaults(func=cmd_sim)


def cmd_sim(args: argparse.Namespace) -> int:
    import dataclasses
    import threading

    from sim_drivers.bench import DEFAULT_MODBUS_PORT, SimulatedBench
    from sim_drivers.scenario import Scenario, load_scenario

    scenario = load_scenario(args.scenario) if args.scenario else Scenario()
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    if args.speed is not None and args.speed <= 0:
        raise UserInputError(f"--speed {args.speed}: give a positive factor (1 = real time)")
    port = DEFAULT_MODBUS_PORT if args.modbus_port is None else args.modbus_port
    if not 0 <= port <= 65535:
        raise UserInputError(f"--modbus-port {port}: give a TCP port 0–65535 (0: any free)")
    bench = SimulatedBench(scenario, speed=args.speed, modbus_port=port, rtu=args.rtu)
    addr = bench.start()
    terminated = False
    try:
        ref = bench.physics.reference
        print(f"turntable: Modbus TCP {addr.modbus_host}:{addr.modbus_port} (device id 1)")
        if addr.rtu_port:
            print(f"turntable: Modbus RTU {addr.rtu_port} (19200 8N1, device id 1)")
        print(f"sensor sub: {addr.sensor_port} (115200 8N1)")
        print(f"speed ×{bench.clock.speed:g}, seed {scenario.seed}; field {ref.total_uT:.3f} µT, "
              f"dip {ref.dip_deg:.2f}° ({ref.source})")
        print("running until Ctrl-C", flush=True)
        threading.Event().wait()
    except KeyboardInterrupt as exc:  # Ctrl-C is how it stops (0); SIGTERM too (143)
        print("stopping", flush=True)
        terminated = isinstance(exc, Terminated)
    finally:
        bench.close()
    return a.EXIT_TERMINATED if terminated else 0


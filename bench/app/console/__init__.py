"""The technician's console (Textual): pick a procedure, run it, answer its prompts.

This package module only declares ``magbench console``; Textual loads when it runs."""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.app import arguments as a
from bench.app.key_commands import add_bench_key_options, bench_sealer
from bench.config import load_config


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench console``."""
    console = sub.add_parser("console", help="the technician's console (Textual)")
    console.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    console.add_argument("--speed", type=a.SPEED, default=50.0, metavar="X",
                         help="speed of the simulated bench")
    console.add_argument("--hardware", action="store_true",
                         help="start with the configured hardware instead of the simulator")
    add_bench_key_options(console, "the runs")
    console.set_defaults(func=cmd_console)


def cmd_console(args: argparse.Namespace) -> int:
    from bench.app.console.app import MagbenchConsole

    config = load_config(args.config)
    sealer = bench_sealer(args, config)  # asked now, on the terminal, before the screen
    console = MagbenchConsole(config, sim=not args.hardware, speed=args.speed, sealer=sealer)
    console.run()
    return a.EXIT_TERMINATED if console.terminated else 0

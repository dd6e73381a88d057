"""The ``magbench`` command line.  User mistakes become one line on stderr and exit code 2."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

from bench import __version__
from bench.app import (
    calibrate_commands,
    certificate_commands,
    config_commands,
    console,
    demo,
    key_commands,
    lab_commands,
    report_commands,
    runner,
    sim_commands,
    store_commands,
    sync_commands,
    tool_commands,
    web_commands,
)
from bench.app.arguments import EXIT_TERMINATED, EXIT_USAGE, OneLineParser
from bench.app.nightly import campaign
from bench.errors import (
    DeviceUnavailable,
    LabConflict,
    LabUnreachable,
    StoreWriteError,
    Terminated,
    UserInputError,
)
from bench.ports import DeviceError

EXIT_DEVICE, EXIT_INTERRUPTED = 4, 130

# Each command module declares its own subcommands; this order is the order of `--help`.
COMMAND_MODULES = (calibrate_commands, sim_commands, runner, store_commands, report_commands,
                   certificate_commands, config_commands, console, demo, campaign,
                   key_commands, tool_commands, lab_commands, sync_commands, web_commands)


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog="magbench", description=__doc__)
    parser.add_argument("--version", action="version", version=f"magbench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.add_parsers(sub)
    return parser


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    raise Terminated("SIGTERM")


def main(argv: Sequence[str] | None = None) -> int:
    # The drivers report link trouble as exceptions with the device's reason; pymodbus's
    # own log lines about the same event would only be a second, rawer message.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a mistake argparse caught (one line)
        return int(exc.code or 0)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_terminated)  # a stop is a Ctrl-C
    try:
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's last flush
        return code
    except StoreWriteError as exc:  # the store stopped taking a run: it failed (exit 1)
        print(f"magbench: error: {exc}", file=sys.stderr)
        return 1
    except UserInputError as exc:
        print(f"magbench: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except LabUnreachable as exc:  # nothing lost: the journal keeps it, the next sync resumes
        print(f"magbench: lab store unreachable: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except LabConflict as exc:  # the sync stopped; nothing was overwritten
        print(f"magbench: error: {exc}", file=sys.stderr)
        return 1
    except Terminated:
        print("magbench: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("magbench: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (DeviceUnavailable, DeviceError) as exc:
        # a device that fails before or outside a run (a run records its own failures)
        print(f"magbench: device error: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except BrokenPipeError:
        # the reader went away (`magbench runs | head`): what it wanted it has; say nothing
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())

"""`sculptbot` command line. Each command lives in its own module, which exposes
`register(subparsers)`; add a module to COMMAND_MODULES to add a command."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMAND_MODULES = [
    "sculptbot.commands.core",  # run, router
    "sculptbot.commands.arm",  # arm grasp, arm state
    "sculptbot.commands.calibrate",  # calibrate the cameras with the calibration object
    "sculptbot.commands.train",  # train tokenizer
    "sculptbot.recorder",  # record
    "sculptbot.recordings",  # recordings info|cat|recover
    "sculptbot.replay",  # replay, replay --check
    "sculptbot.launch",  # up
    "sculptbot.status",  # status
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sculptbot", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

"""`sculptbot` command line. Each command lives in a module exposing `register(subparsers)`; add the
command word and its module to COMMANDS to add a command."""
from __future__ import annotations

import argparse
import faulthandler
import importlib
import logging
import os
import re
import signal
import sys
import threading

from sculptbot.runtime.signals import detach_hung_up_terminal

# command -> the module that registers it. Only the module of the command being run is imported, so a
# `sculptbot run adder` process does not pay for torch or open3d.
COMMANDS = {
    "run": "sculptbot.apps.commands.core",
    "router": "sculptbot.apps.commands.core",
    "up": "sculptbot.apps.commands.up",
    "custodian": "sculptbot.apps.commands.custodian",
    "status": "sculptbot.apps.commands.status",
    "record": "sculptbot.apps.commands.record",
    "recordings": "sculptbot.apps.commands.recordings",
    "replay": "sculptbot.apps.commands.replay",
    "view": "sculptbot.apps.commands.view",
    "arm": "sculptbot.apps.commands.arm",
    "calibrate": "sculptbot.apps.commands.calibrate",
    "train": "sculptbot.apps.commands.train",
    "eval": "sculptbot.apps.commands.eval",
    "demo": "sculptbot.apps.commands.demo",
    "collect": "sculptbot.apps.commands.collect",
    "sculpt": "sculptbot.apps.commands.sculpt",
    "planner": "sculptbot.apps.commands.planner",
    "targets": "sculptbot.apps.commands.targets",
    "chaos": "sculptbot.apps.commands.chaos",
    "certs": "sculptbot.apps.commands.certs",
}


class Terminated(KeyboardInterrupt):
    """SIGTERM (`timeout`, `kill`, a process manager), raised as a Ctrl-C is, so that a command's cleanup runs:
    `sculpt --launch` stops its recorder (the file is finished) and the cell it launched. Commands that serve
    (run, up, record, replay, custodian) install their own handler and stop in their own way."""


def _raise_terminated(signum, frame):
    raise Terminated()


class HangUp(Terminated):
    """SIGHUP (its terminal closed, an ssh link dropped), raised as SIGTERM is: by default it ended a command
    on the spot (`sculpt` without its episode log, PNG or a word on where the clay was left)."""


def _raise_hang_up(signum, frame):
    detach_hung_up_terminal()   # the closed terminal fails every write: the command's cleanup goes on without
    raise HangUp()




def _readable(text: str) -> str:
    """An exception's text for the one-line report: no Rust source path, and a hint for the commonest."""
    from sculptbot.runtime.session import RUST_SOURCE   # zenoh's errors end with where in its Rust code they arose
    text = RUST_SOURCE.sub("", text)
    if text.startswith("Unable to connect to any of"):
        text += " (no router answered there: is `sculptbot up` or `sculptbot router` running, and --connect right?"
        if "tls/" in text:
            text += (" Over TLS a refused handshake looks the same: a certificate from another CA than the "
                     "router's, an expired one, or a key that is not the certificate's; the router's log says which")
        text += ")"
    elif "failed to lookup address information" in text:
        text += " (a host name in --connect or --listen that this machine cannot resolve)"
    elif "invalid socket address" in text:
        text += " (that protocol takes an IP address and port there, e.g. udp/10.0.0.2:7447)"
    return text


def _bad_input_types() -> tuple[type, ...]:
    """Exceptions that mean the user's input was wrong (exit 2); anything else is a runtime failure (1)."""
    from sculptbot.runtime.messages import MessageError
    return (ValueError, KeyError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            MessageError)


# argparse takes only -5 and -.5 for negative numbers; it read "--rate -inf" or "--delay -1e3" as a flag after
# --rate ("expected one argument"), so the range check that names the value never saw it.
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\d*\.\d+)(e[-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that reads negative numbers written any way float() reads them as values (its
    subcommands' parsers are of this class too: add_subparsers makes them of its parent's type)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="sculptbot", description="SculptBot: sculpt clay with a robot arm, "
                                     "as services on a Zenoh message bus.")
    parser.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS, help=", ".join(LOG_LEVELS))
    parser.add_argument("--verbose", action="store_true",
                        help="also other libraries' INFO lines (franky-sim's per motion, ...); without it they show "
                             f"from WARNING up. Inherited by the processes a command starts ({VERBOSE_ENV}=1)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = [COMMANDS[only]] if only in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


VERBOSE_ENV = "SCULPTBOT_VERBOSE"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


class _QuietLibraries(logging.Filter):
    """What a person reads is SculptBot's own progress: other loggers pass from WARNING up (--verbose: all)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.name.startswith("sculptbot") or record.levelno >= logging.WARNING


def configure_logging(level: str, verbose: bool) -> None:
    logging.basicConfig(level=level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if verbose:
        os.environ[VERBOSE_ENV] = "1"  # the processes this one starts (up -> run, demo -> up) say as much
    else:
        for handler in logging.getLogger().handlers:
            handler.addFilter(_QuietLibraries())


def _command_of(argv: list[str]) -> str | None:
    """The command word of argv (the first argument that is not an option or an option's value)."""
    rest = list(argv)
    while rest:
        arg = rest.pop(0)
        if arg == "--log-level":
            rest = rest[1:]
        elif not arg.startswith("-"):
            return arg
    return None


def _usage_line(text: str, command: str) -> str:
    """A command's `raise SystemExit("...")` as one line that says which command refused what, in one form
    whatever the message began with: `sculptbot COMMAND: error: WHY` (README, "Running services")."""
    text = text.removeprefix("sculptbot ")
    head, sep, why = text.partition(": ")
    if not (sep and head.split(" ")[0] == command):   # the message does not name its command
        head, why = command, text
    return f"sculptbot {head}: {why}" if why.startswith("error: ") else f"sculptbot {head}: error: {why}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(_command_of(argv)).parse_args(argv)
    configure_logging(args.log_level, args.verbose or os.environ.get(VERBOSE_ENV) == "1")
    on_main = threading.current_thread() is threading.main_thread()   # signal handlers live on it only
    # A zenoh session an interrupt left open holds the interpreter's exit for ever: main closes what it opened
    # (in-process callers, tests, keep theirs). The bus module is looked up, not imported: --help needs no zenoh.
    bus = sys.modules.get("sculptbot.runtime.bus")
    held = bus.open_buses() if bus else set()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if on_main else None
    # `nohup sculptbot ...` keeps SIGHUP ignored: that is what the user asked of nohup.
    hang_up = on_main and signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN
    previous_hup = signal.signal(signal.SIGHUP, _raise_hang_up) if hang_up else None
    if on_main and hasattr(signal, "SIGUSR1"):   # `kill -USR1 PID`: every thread's stack on stderr (a hang's where)
        try:
            faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
        except (AttributeError, ValueError, OSError):   # stderr is no file (main() called in-process, captured)
            pass
    try:
        return int(args.func(args) or 0)
    except SystemExit as exc:
        if not isinstance(exc.code, str):   # argparse's own exits, and commands' exit statuses
            raise
        print(_usage_line(exc.code, args.command), file=sys.stderr)   # a command refused its arguments
        return 2
    except BrokenPipeError:   # `sculptbot status | head`: the reader has what it wanted; as a shell tool ends
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # the final flush must not fail again
        except (OSError, ValueError):
            pass
        return 128 + signal.SIGPIPE
    except KeyboardInterrupt as exc:
        if isinstance(exc, HangUp):
            print(f"sculptbot {args.command}: hung up (SIGHUP: its terminal closed)", file=sys.stderr)
            return 128 + signal.SIGHUP
        terminated = isinstance(exc, Terminated)
        print(f"sculptbot {args.command}: {'terminated (SIGTERM)' if terminated else 'interrupted'}", file=sys.stderr)
        return 128 + (signal.SIGTERM if terminated else signal.SIGINT)
    except Exception as exc:  # one line a person can act on; the traceback only when asked for
        if args.log_level.upper() == "DEBUG":
            raise
        bad_input = isinstance(exc, _bad_input_types())
        text = _readable(exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc))
        # Bad input names what was wrong, and that is all its reader needs; a failure is the program's, so it
        # says what kind of exception it was and how to see where.
        hint = "" if bad_input else f" ({type(exc).__name__}; --log-level DEBUG shows the traceback)"
        print(f"sculptbot {args.command}: {'error' if bad_input else 'failed'}: {text or type(exc).__name__}{hint}",
              file=sys.stderr)
        return 2 if bad_input else 1
    finally:
        if on_main:   # main() called in-process (tests) leaves no handler behind
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        if hang_up:
            signal.signal(signal.SIGHUP, signal.SIG_DFL if previous_hup is None else previous_hup)
        bus = sys.modules.get("sculptbot.runtime.bus")
        if bus is not None:
            bus.close_all(keep=held)


if __name__ == "__main__":
    sys.exit(main())

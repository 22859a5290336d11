"""argparse types for the commands' numeric flags, and the parsers of NAME=FILE and JSON flags: a value out
of range or of the wrong form is a usage error that says what is expected (exit 2, before the command does
anything), not a failure halfway through."""
from __future__ import annotations

import argparse
import json
import math

from sculptbot.interfaces.planner import MAX_SEED, MAX_STEPS


def int_in(lo: int, hi: int):
    """A whole number in lo..hi."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number in {lo}..{hi}, got {text!r}") from None
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {n}")
        return n
    parse.__name__ = f"int in {lo}..{hi}"
    return parse


def folder(text: str) -> str:
    """argparse type of an output folder: refused, naming it, when it exists and is not a folder (the OS would
    say only "[Errno 17] File exists" once the job had started)."""
    import os
    if os.path.exists(text) and not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder; give a folder")
    return text


def nonnegative_int(text: str) -> int:
    n = int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 (off) or more, got {n}")
    return n


def grasp_budget(text: str) -> int:
    """--max-grasps: at least one grasp, at most what a plan request can number."""
    return int_in(1, MAX_STEPS)(text)


def planning_seed(text: str) -> int:
    """--seed / --seeds: what a plan request carries (unsigned 32-bit)."""
    return int_in(0, MAX_SEED)(text)


def named_files(items: list[str], flag: str, example: str) -> dict[str, str]:
    """["NAME=FILE", ...] -> {NAME: FILE}, or a usage error naming the flag and the item that is not one."""
    out = {}
    for item in items:
        name, eq, path = item.partition("=")
        if not (eq and name.strip() and path.strip()):
            raise SystemExit(f"{flag} expects NAME=FILE (e.g. {example}), got {item!r}")
        out[name.strip()] = path.strip()
    return out


def json_object(text: str, flag: str) -> dict:
    """A flag's JSON object, or a usage error naming the flag and where the JSON breaks."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"{flag}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno}): {text!r}") from None
    if not isinstance(value, dict):
        raise SystemExit(f"{flag} must be a JSON object ({{\"key\": value, ...}}), got {text!r}")
    return value


def finite_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive_seconds(text: str) -> float:
    """A finite duration of more than 0 seconds."""
    try:
        seconds = finite_number(text)
    except argparse.ArgumentTypeError:
        seconds = math.nan
    if not seconds > 0:
        raise argparse.ArgumentTypeError(f"must be more than 0 seconds (and finite), got {text}")
    return seconds


def number_in(low: float, high: float, unit: str = ""):
    """A finite number from low to high (argparse names the flag when it refuses one)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(value) and low <= value <= high):   # inf, nan, or past what a timer holds
            raise argparse.ArgumentTypeError(f"must be a number from {low:g} to {high:g}{unit}, got {text}")
        return value
    return parse


class RayAddress(argparse.Action):
    """`--ray [ADDRESS]`: refused at once, a usage error, where Ray is not installed (the run's output folder
    and lock were made, and its resume report printed, before the pool found out)."""

    def __call__(self, parser, namespace, value, option_string=None):
        import importlib.util
        if importlib.util.find_spec("ray") is None:
            parser.error(f"{option_string} needs Ray: pip install -e '.[cluster]' (make test installs it)")
        setattr(namespace, self.dest, value)

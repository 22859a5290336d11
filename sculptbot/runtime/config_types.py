"""A service's config values against its Config dataclass's annotations, before the service starts.

A launch file or `--set` gives values as YAML reads them; a wrong kind (`threads: many`, `period_s: abc`)
used to pass `up --dry-run` and fail once the service ran, or worse, run wrong. `check_values` refuses it,
naming the key, the value and the kind the field wants; `Config.__post_init__`, where a service defines one,
then checks ranges (it runs when the dataclass is built). Whole numbers are accepted for float fields; a
bool is not a number here, and a number is not a bool.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import math
import re
import types
import typing

import yaml


def check_values(kind: str, config_class: type, values: dict) -> None:
    """ValueError naming the first key whose value is not of its field's annotated kind."""
    hints = typing.get_type_hints(config_class)
    for field in dataclasses.fields(config_class):
        if field.name in values and field.name in hints and not _matches(values[field.name], hints[field.name]):
            value, hint = values[field.name], hints[field.name]
            raise ValueError(f"{kind}: config {field.name} must be {_describe(hint)}, got {value!r}")


# A number with an exponent that YAML 1.1 (PyYAML) takes for text: it wants a dot and a signed exponent
# (1.0e+3), so `timeout_s: 1e3` was refused as "got '1e3'". Launch files (launch_file.py) and `--set` values
# (yaml_value) read these as numbers, as YAML 1.2 does.
EXPONENT_AS_TEXT = re.compile(r"[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+")


def read_exponents_as_numbers(loader: type) -> type:
    """Teach a yaml.SafeLoader subclass to read 1e3, 1e-3 and 5E3 as floats; returns it."""
    loader.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(f"^{EXPONENT_AS_TEXT.pattern}$"),
                                 list("-+0123456789."))
    return loader


class _ValueLoader(yaml.SafeLoader):
    pass


read_exponents_as_numbers(_ValueLoader)


def yaml_value(text: str):
    """One `--set KEY=VALUE` value as a launch file would read it (yaml.YAMLError when it does not read)."""
    return yaml.load(text, Loader=_ValueLoader)


def build(kind: str, config_class: type, values: dict):
    """config_class(**values), its kinds checked first and a ValueError from its __post_init__ named."""
    check_values(kind, config_class, values)
    try:
        return config_class(**values)
    except ValueError as exc:
        raise _named(exc, f"{kind}: config {exc}") from None


class NotHere(ValueError):
    """A config problem of this machine rather than of the config: a file it names is not here, a GPU it
    names this host lacks. `up --dry-run --machine M`, a preview of another machine's processes, only warns
    of these (that machine may have them); everywhere else they are errors like any other."""


def _named(exc: ValueError, text: str) -> ValueError:
    """`exc` with the message `text`, of its own class where that takes one message (the sim camera's
    NoDefaultCamera is a KeyError too), else a ValueError."""
    try:
        named = type(exc)(text)
    except Exception:
        return ValueError(text)
    return named if str(named) == text else ValueError(text)


def at_least(config, minimum: float, *keys: str) -> None:
    """For a Config's __post_init__: each named value is at least `minimum` (None passes: "the default";
    NaN does not)."""
    for key in keys:
        value = getattr(config, key)
        if value is not None and not value >= minimum:
            raise ValueError(f"{key} must be at least {minimum}, got {value}")


def above(config, minimum: float, *keys: str) -> None:
    """For a Config's __post_init__: each named value is more than `minimum` (None passes; NaN does not)."""
    for key in keys:
        value = getattr(config, key)
        if value is not None and not value > minimum:
            raise ValueError(f"{key} must be more than {minimum}, got {value}")


def at_most(config, maximum: float, *keys: str) -> None:
    """For a Config's __post_init__: each named value is at most `maximum` (None passes; NaN does not)."""
    for key in keys:
        value = getattr(config, key)
        if value is not None and not value <= maximum:
            raise ValueError(f"{key} must be at most {maximum}, got {value}")


def finite(config) -> None:
    """For a Config's __post_init__: every float field is a finite number (`--lr inf`, `--clip nan` train a
    model of NaNs)."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{f.name} must be a finite number, got {value}")


_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9_-]{1,63}(?<!-)")   # "_": /etc/hosts takes it


def host_problem(host, port_note: str = "") -> str | None:
    """Why `host` is not an address alone (an IP address or a host name, without a port, scheme or path), or
    None: for a Config's __post_init__ (the arm's franky `host`, the world's `robot_host`). `port_note` says
    why no port is given (libfranka's are fixed)."""
    if not isinstance(host, str) or not host:
        return "an address is needed (an IP address such as 172.16.0.2, or a host name)"
    if any(c.isspace() for c in host):
        return "an address holds no spaces"
    try:
        ipaddress.ip_address(host)
        return None
    except ValueError:
        pass
    if "://" in host or "/" in host:
        return "the address alone, without a scheme or path (e.g. 172.16.0.2)"
    if ":" in host:   # not an IPv6 address (tried above), and no host name has one
        return "the address alone, without a port or brackets" + (f" ({port_note})" if port_note else "")
    labels = host.rstrip(".").split(".")
    if all(label.isdigit() for label in labels):
        return "not an IP address (four numbers 0-255, e.g. 172.16.0.2)"
    if len(host) > 253 or not all(_HOST_LABEL.fullmatch(label) for label in labels):
        return "neither an IP address nor a host name (letters, digits, '-' and '_' between dots)"
    return None


def _matches(value, hint) -> bool:
    origin = typing.get_origin(hint)
    if hint is typing.Any or isinstance(hint, typing.TypeVar):
        return True
    if hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, h) for h in typing.get_args(hint))
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    if hint in (list, tuple) or origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return len(args) != 1 or all(_matches(v, args[0]) for v in value)
    if hint is dict or origin is dict:
        return isinstance(value, dict)
    return True   # a kind this check does not know: the service's own code decides


def _describe(hint) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if hint is type(None):
        return "null"
    names = {bool: "true or false", int: "a whole number", float: "a finite number", str: "text", list: "a list",
             dict: "a mapping"}
    return names.get(hint, names.get(typing.get_origin(hint), getattr(hint, "__name__", str(hint))))

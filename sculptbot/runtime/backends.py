"""Pluggable device backends: a service kind (camera, arm) whose implementation is chosen by its config's
`backend` key, from an entry-point group, the way planners are (pyproject.toml).

Each backend class carries its own `Config` dataclass. A service's config stays one flat mapping, as a
launch file writes it (`{backend: realsense, name: cam0, serial: "..."}`): the keys of the service's own
Config and those of the chosen backend's Config, checked together, so a key that neither knows is an error
naming both sets. The service's Config holds the backend's as `backend_config`; `config_dict()` flattens
them again for ServiceInfo, which is how `replay --check` rebuilds the same service from a recording.

Adding a backend is one new module with a class and its Config, plus one entry-point line: no existing
module changes (DEVELOPERS.md, "a camera or arm backend").
"""
from __future__ import annotations

import dataclasses
from importlib.metadata import entry_points

from sculptbot.runtime import config_types
from sculptbot.runtime.service import Service


def installed_backends(group: str) -> list[str]:
    return sorted(ep.name for ep in entry_points(group=group))


def load_backend(group: str, name: str, what: str = "") -> type:
    """The backend class registered as `name` in `group`; its module (and so any SDK it needs) is imported
    only now."""
    found = [ep for ep in entry_points(group=group) if ep.name == name]
    if not found:
        raise ValueError(f"unknown {what + ' ' if what else ''}backend {name!r} "
                         f"(installed in {group}: {installed_backends(group)})")
    cls = found[0].load()
    if not dataclasses.is_dataclass(getattr(cls, "Config", None)):
        raise TypeError(f"backend {name!r} ({cls.__module__}.{cls.__name__}) has no Config dataclass")
    return cls


class BackendService(Service):
    """A service whose device is a backend. Subclasses set `backend_group`; their Config has a `backend`
    name and a `backend_config` (None: the backend's defaults) besides the service's own fields."""
    backend_group: str = ""

    def __init__(self, config=None, name: str | None = None):
        super().__init__(config, name)
        self.backend_class = load_backend(self.backend_group, self.config.backend, self.kind)
        if self.config.backend_config is None:
            self.config.backend_config = self.backend_class.Config()
        elif not isinstance(self.config.backend_config, self.backend_class.Config):
            raise TypeError(f"{self.kind}: backend {self.config.backend!r} takes a "
                            f"{self.backend_class.__name__}.Config, got {type(self.config.backend_config).__name__}")

    @classmethod
    def _own_fields(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls.Config)} - {"backend_config"}

    @classmethod
    def _split(cls, config: dict) -> tuple[type, dict, dict]:
        """(backend class, the service's keys, the backend's keys) of a flat config; ValueError naming any key
        that neither takes."""
        backend = config.get("backend", cls.Config().backend)
        backend_class = load_backend(cls.backend_group, backend, cls.kind)
        own, theirs = cls._own_fields(), {f.name for f in dataclasses.fields(backend_class.Config)}
        if own & theirs:  # a backend may not shadow a service field: the flat mapping would be ambiguous
            raise TypeError(f"backend {backend!r} redefines the {cls.kind} service's keys {sorted(own & theirs)}")
        unknown = set(config) - own - theirs
        if unknown:
            raise ValueError(f"{cls.kind}: unknown config keys {sorted(unknown)} (the service's: {sorted(own)}; "
                             f"the {backend!r} backend's: {sorted(theirs)})")
        return (backend_class, {k: v for k, v in config.items() if k in own},
                {k: v for k, v in config.items() if k in theirs})

    @classmethod
    def check_config(cls, config: dict, name: str | None = None):
        """The Config of a flat config mapping, its backend's inside, or a ValueError naming the key that
        neither takes or the first value of the wrong kind or range (sculptbot/runtime/config_types.py)."""
        backend_class, own, theirs = cls._split(dict(config))
        backend_config = config_types.build(f"{cls.kind} ({backend_class.__name__})", backend_class.Config, theirs)
        # Built as every service's is (config_types.build), so a range refused by the service's own Config (or
        # by a backend's check of the service's settings, `check_stream`) reads "camera: config width ...".
        return config_types.build(cls.kind, cls.Config, {**own, "backend_config": backend_config})

    def config_dict(self) -> dict:
        flat = {k: v for k, v in dataclasses.asdict(self.config).items() if k != "backend_config"}
        return {**flat, **dataclasses.asdict(self.config.backend_config)}

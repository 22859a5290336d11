"""A service's config values are checked against its Config's annotations and ranges where the config is
built (sculptbot/runtime/config_types.py), so `up --dry-run` and `run` refuse a wrong value before anything
serves, naming the service, the key and the value. In process, no bus."""
from __future__ import annotations

import dataclasses
from importlib.metadata import entry_points

import pytest

from sculptbot.runtime import config_types
from tests.conftest import refused

SIM_LAUNCH = "launch/sim.yaml"


@pytest.mark.parametrize("old, new, expect", [
    ("{weights: dynamics_rim_w128.pt, threads: 2}", "{weights: dynamics_rim_w128.pt, threads: many}",
     r"service 'model': model: config threads must be a whole number, got 'many'"),
    ("{weights: dynamics_rim_w128.pt, threads: 2}", "{weights: dynamics_rim_w128.pt, threads: -3}",
     "model: config threads must be at least 1, got -3"),
    ("{fidelity: default, robot_host: 127.0.0.2}", "{fidelity: ultra, robot_host: 127.0.0.2}",
     r"world: config fidelity must be one of \['default', 'fast'\], got 'ultra'"),
    ("dynamics_factor: 0.5", "dynamics_factor: -5", r"arm \(FrankyBackend\): config dynamics_factor must be in \(0, 1\]"),
    ("{name: cam0, trigger: true}", "{name: cam0, trigger: maybe}", "config trigger must be true or false, got 'maybe'"),
    # Checked in the service's __init__ before, which a dry run never calls: they passed it.
    ("realtime: ignore", "realtime: bogus", r"arm \(FrankyBackend\): config realtime must be auto, enforce or ignore"),
    ("{name: cam0, trigger: true}", "{name: cam0, trigger: true, reopen_after: 0}", "reopen_after must be at least 1, got 0"),
    ("{name: cam0, trigger: true}", "{name: cam0, trigger: true, compression: jpeg}", "camera: config compression 'jpeg': expected"),
    ("{name: cam0, trigger: true}", "{name: cam0, trigger: true, compression: zstd+jpeg, jpeg_quality: 500}",
     "jpeg_quality must be in 1..95, got 500"),
    ("{name: cam0, trigger: true}", "{name: cam0, trigger: true, fps: 0}", "fps must be more than 0, got 0"),
    ("  - name: planner\n    kind: planner", "  - name: planner\n    kind: planner\n    config: {planner: cem, options: {sigma: wide}}",
     "planner: config planner 'cem': sigma must be a finite number, got 'wide'"),
])
def test_up_dry_run_refuses_a_config_value_of_the_wrong_kind_or_range(tmp_path, capsys, old, new, expect):
    text = open(SIM_LAUNCH).read()
    assert old in text
    broken = tmp_path / "broken.yaml"
    broken.write_text(text.replace(old, new, 1))
    line = refused(capsys, expect, ["up", "--dry-run", str(broken)])
    assert str(broken) in line   # file:line names where


@pytest.mark.parametrize("argv, expect", [
    (["run", "ticker", "--set", "period_s=abc"], "ticker: config period_s must be a finite number, got 'abc'"),
    (["run", "ticker", "--set", "period_s=0"], "ticker: config period_s must be more than 0, got 0"),
    (["run", "adder", "--config-json", '{"topic": 5}'], "adder: config topic must be text, got 5"),
])
def test_run_refuses_a_bad_value_before_it_serves(capsys, argv, expect):
    refused(capsys, expect, argv + ["--robot", "nobody-here"])


def test_every_services_defaults_pass_their_own_checks():
    for ep in entry_points(group="sculptbot.services"):
        service = ep.load()
        config = service.check_config({})
        own = {k: v for k, v in dataclasses.asdict(config).items() if k != "backend_config"}
        config_types.check_values(service.kind, service.Config, own)


def test_kinds():
    @dataclasses.dataclass
    class Config:
        n: int = 1
        x: float = 0.5
        name: str = "a"
        on: bool = False
        size: int | None = None
        pose: list | None = None
        names: list[str] = dataclasses.field(default_factory=list)

    good = {"n": 3, "x": 2, "name": "b", "on": True, "size": None, "pose": [[1, 0], [0, 1]], "names": ["p", "q"]}
    config_types.check_values("demo", Config, good)
    for key, value, kind in (("n", 1.5, "a whole number"), ("n", True, "a whole number"), ("x", "fast", "finite"),
                             ("x", float("nan"), "finite"), ("on", 1, "true or false"), ("size", "big", "or null"),
                             ("names", ["p", 3], "a list"), ("pose", "eye", "a list or null")):
        with pytest.raises(ValueError, match=f"demo: config {key} must be .*{kind}"):
            config_types.check_values("demo", Config, {**good, key: value})

"""A command's arguments are checked before it launches, records or connects anything: a mistake is one line
naming the flag and what was wrong, exit 2, no traceback. In process (sculptbot.apps.cli.main), no bus."""
from __future__ import annotations

import pytest

from sculptbot.apps.cli import main


def usage_error(capsys, argv: list[str]) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:   # argparse's own usage errors
        rc = exc.code
    return rc, capsys.readouterr().err


CASES = [
    (["sculpt", "--target", "X", "--max-grasps", "0"], "argument --max-grasps: must be in 1..1000, got 0"),
    (["sculpt", "--target", "X", "--seed", "-5"], "argument --seed: must be in 0..4294967295, got -5"),
    (["sculpt", "--target", "X", "--max-grasps", "many"], "expected a whole number in 1..1000, got 'many'"),
    (["sculpt", "--target", "X", "--planner", "geometic", "--launch", "launch/sim.yaml"],
     "--planner 'geometic': no such planner (installed: cem, "),
    (["sculpt", "--target", "X", "--planner-option", "widths=300"], "--planner-option needs --planner NAME"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "widths=-3"],
     "planner 'cem-rim': widths must be in 0..10000, got -3"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "widths"], "expects KEY=VALUE"),
    (["eval", "sculpt", "--seeds", "0", "-1"], "argument --seeds: must be in 0..4294967295"),
    (["eval", "sculpt", "--oracle-keep", "65"], "argument --oracle-keep: must be in 1..64"),
    (["eval", "sculpt", "--workers", "0", "--report", "{tmp}/r"], "--workers 0 (one per cluster CPU) needs --ray"),
    (["eval", "sculpt", "--methods", "foo/random-data", "--report", "{tmp}/r"],
     "eval sculpt: method foo/random-data: unknown planner 'foo'"),
    (["eval", "sculpt", "--methods", "cem/random-data", "--planner-option", "samples=abc", "--report", "{tmp}/r"],
     "--planner-option for cem/random-data: planner 'cem': samples must be a finite number, got 'abc'"),
    (["eval", "sculpt", "--methods", "cem/random-data", "--planner-option", "samples=1.5", "--report", "{tmp}/r"],
     "samples must be a whole number, got 1.5"),
    (["eval", "sculpt", "--targets", "X", "nope", "--report", "{tmp}/r"], "--targets: target 'nope' is neither"),
    (["eval", "sculpt", "--weights", "foo", "--report", "{tmp}/r"], "--weights expects NAME=FILE"),
    (["eval", "sculpt", "--report-only", "--report", "{tmp}/empty"], "--report-only: no runs in"),
    (["eval", "dynamics", "--model", "foo"], "--model expects NAME=FILE"),
    (["eval", "dynamics", "--model", "mine={tmp}/nope.pt"], "no weights file for mine"),
    (["planner", "use", "geometric", "--set", "samples="], "'samples=': no value after '='"),
    (["planner", "use", "cem", "--set", "clusters=-1"], "planner 'cem': clusters must be in 1..1000, got -1"),
    (["planner", "use", "geometric", "--set", "samples=on"], "samples must be a finite number, got True"),
    (["planner", "use", "geometric", "--wait", "-5"], "argument --wait: must be more than 0 seconds"),
    (["--log-level", "garbage", "planner", "list"], "argument --log-level: invalid choice: 'GARBAGE'"),
    (["replay"], "no recording given: sculptbot replay FILE"),
    (["replay", "{tmp}", "--check", "fusion"], "a folder, not a recording"),
]


@pytest.mark.parametrize("argv, expect", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_usage_mistakes_are_one_line_errors_before_anything_starts(capsys, tmp_path, argv, expect):
    rc, err = usage_error(capsys, [a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert rc == 2, err
    assert expect in err and "Traceback" not in err, err
    assert len([line for line in err.splitlines() if line.startswith("sculptbot")]) == 1, err
    assert not (tmp_path / "r").exists() and not (tmp_path / "empty").exists()   # nothing was made


def test_planner_options_take_their_defaults_kind():
    from services.planner.planners import load_planner
    cem = load_planner("cem")
    options = cem.resolve_options({"samples": "1e3", "initial": 600.0, "sigma": "0.2", "ee_width": 0.02})
    assert options["samples"] == 1000 and isinstance(options["samples"], int) and options["sigma"] == 0.2
    for bad, match in (({"iterations": "three"}, "iterations must be a finite number"),
                       ({"elites": 2.5}, "elites must be a whole number"), ({"sigma": float("inf")}, "finite"),
                       ({"ee_width": 1.0}, r"ee_width must be in 0.001..0.08"),
                       ({"min_gain_rel": -1}, r"min_gain_rel must be in 0.0..1.0")):
        with pytest.raises(ValueError, match=match):
            cem.resolve_options(bad)
    with pytest.raises(ValueError, match="z_reading must be str"):
        load_planner("geometric").resolve_options({"z_reading": 3})

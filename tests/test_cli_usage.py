"""A command's arguments are checked before it launches, records or connects anything: a mistake is one line
naming the flag and what was wrong, exit 2, no traceback. In process (sculptbot.apps.cli.main), no bus."""
from __future__ import annotations

import pytest

from sculptbot.apps.cli import main
from tests.conftest import refused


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
    (["sculpt", "--target", "X", "--launch", "launch/sim.yaml", "--robot", "cell9"],
     "--robot would not apply: --launch launch/sim.yaml starts its cell on robot 'sim'"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "widths=-3"],
     "planner 'cem-rim': widths must be in 0..10000, got -3"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "widths"], "expects KEY=VALUE"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "widths=[1"],
     "--planner-option widths: '[1' is not a value (expected ',' or ']'"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "widths=~"], "null is no value"),
    (["sculpt", "--target", "X", "--planner", "cem-rim", "--planner-option", "elites=0"],
     "planner 'cem-rim': elites must be in 1..initial (600), got 0"),
    (["eval", "sculpt", "--methods", "cem/random-data", "--planner-option", "samples=[1,2]", "--report", "{tmp}/r"],
     "samples must be a finite number, got [1, 2]"),   # one value: the comma inside [] does not split it
    (["eval", "sculpt", "--seeds", "0", "-1"], "argument --seeds: must be in 0..4294967295"),
    (["eval", "sculpt", "--oracle-keep", "65"], "argument --oracle-keep: must be in 1..64"),
    (["eval", "sculpt", "--workers", "0", "--report", "{tmp}/r"], "--workers 0 (one per cluster CPU) needs --ray"),
    (["eval", "sculpt", "--methods", "foo/random-data", "--report", "{tmp}/r"],
     "eval sculpt: error: method foo/random-data: unknown planner 'foo'"),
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
    (["eval", "sculpt", "--fidelity", "ultra"], "argument --fidelity: invalid choice: 'ultra'"),
    (["collect", "demo", "--shapes", "sphere", "--out", "{tmp}/r"], "collect demo: error: target 'sphere' is neither"),
    (["collect", "demo", "--planner", "nosuch", "--out", "{tmp}/r"], "--planner 'nosuch': no such planner"),
    (["collect", "demo", "--planner-options", "{bad", "--out", "{tmp}/r"], "--planner-options: not JSON (Expecting"),
    (["collect", "demo", "--samples", "1", "--out", "{tmp}/r"], "argument --samples: must be in 2..64"),
    (["collect", "demo", "--seed", "50000", "--out", "{tmp}/r"], "argument --seed: must be in 0..42947, got 50000"),
    (["collect", "demo", "--per-shape", "20000", "--out", "{tmp}/r"], "is 120000 trajectories, more than one"),
    (["collect", "random", "--trajectories", "0"], "argument --trajectories: must be in 1..1000000"),
    (["collect", "random", "--workers", "3", "--out", "{tmp}/r"], "--workers takes effect only with --in-process"),
    (["collect", "random", "--in-process", "--grasps", "5", "--out", "data/random.npz"],
     "data/random.npz holds trajectories of [10] grasps, not 5"),
    (["targets", "reachable", "--out", "data/random.npz"], "data/random.npz: not a reachable-targets file"),
    (["train", "dynamics", "--steps", "0", "--out", "{tmp}/r"], "steps must be at least 1, got 0"),
    (["train", "dynamics", "--test-fraction", "5", "--out", "{tmp}/r"], "test_fraction must be in (0, 1)"),
    (["train", "tokenizer", "--preset", "nosuch", "--out", "{tmp}/r"], "preset must be one of"),
    (["train", "dynamics", "--data", ",", "--out", "{tmp}/r"], "',': no dataset named"),
    (["train", "dynamics", "--data", "{tmp}/none.npz", "--out", "{tmp}/r"], "none.npz: no such dataset"),
    (["train", "tokenizer", "--model-json", "[1]", "--out", "{tmp}/r"], "--model-json must be a JSON object"),
    (["train", "dynamics", "--tokenizer", "{tmp}/none.pth", "--out", "{tmp}/r"], "none.pth: no such file"),
    (["train", "dynamics", "--tokenizer", "data/README.md", "--out", "{tmp}/r"],
     "data/README.md: not a tokenizer weights file"),
    (["run", "adder", "--config-json", "{bad"], "--config-json: not JSON (Expecting property name"),
    (["run", "adder", "--name", "a/b"], "argument --name: 'a/b': letters, digits"),
    (["status", "--robot", "x/y"], "argument --robot: 'x/y': letters, digits"),
    (["status", "--connect", "bogus"], "'bogus' is not an endpoint: PROTOCOL/ADDRESS"),
    (["status", "--config", "{tmp}/none.json5"], "none.json5: no such file"),
    (["status", "--config", "{tmp}"], ": is a folder; give a zenoh JSON5 config file"),
    (["status", "--connect", "tcp/127.0.0.1:99999"], "port in 1..65535"),
    (["router", "--listen", "tcp/127.0.0.1:0"], "a router needs a fixed port"),
    (["status", "--timeout", "-1"], "argument --timeout: must be more than 0 seconds"),
    (["record", "-o", "{tmp}/r", "--topics", "a//b"], "'a//b' is not a key expression (Invalid Key Expr"),
    (["recordings", "cat", "{tmp}/r", "--topics", "a//b"], "is not a key expression"),
    (["view", "--port", "99999"], "argument --port: must be in 0..65535"),
    (["status", "--connect", "foo/127.0.0.1:7447"], "'foo' is not a zenoh protocol (one of tcp, udp, tls"),
    (["status", "--listen", "tcp/:7447"], "'tcp/:7447': no host before the port"),
    (["status", "--connect", "tls/127.0.0.1"], "'tls/127.0.0.1': no port after the host; e.g. tls/127.0.0.1:7447"),
    (["arm", "grasp", "0.5", "0", "nan", "0", "0.02"], "argument z: must be a finite number, got nan"),
    (["certs", "init", "{tmp}/r", "--machines", "pc=10.0.0.2", "pc=10.0.0.3"], "--machines names 'pc' twice"),
    (["certs", "init", "{tmp}/r", "--machines", "pc=not an address"], "is neither an IP address nor a host name"),
    (["chaos", "--faults", "nosuch", "--out", "{tmp}/r"], "--faults: unknown ['nosuch']"),
    (["calibrate", "--cameras", ",", "--robot", "nobody-here"], "--cameras ',' names no camera"),
    (["calibrate", "--out", "{tmp}/no/such/cal.yaml", "--robot", "nobody-here"], "no folder"),
    (["calibrate", "--out", "{tmp}", "--robot", "nobody-here"], "is a folder; give the calibration file's path"),
    (["calibrate", "--out", "README.md", "--robot", "nobody-here"], "exists and is not a calibration file"),
    (["targets", "reachable", "--shapes", "sphere", "--out", "{tmp}/r"], "--shapes ['sphere']: not library shapes"),
    (["targets", "reachable", "--shortlist", "60", "--explore", "10", "--out", "{tmp}/r"], "at most 64, got 70"),
    (["targets", "reachable", "--seed", "-1", "--out", "{tmp}/r"], "argument --seed: must be in 0..4294967295"),
    (["targets", "reachable", "--grasps", "17", "--out", "{tmp}/r"], "argument --grasps: must be in 1..16"),
    (["targets", "reachable", "--out", "{tmp}/no/such/r.npz"], "no/such: no such folder"),
    (["targets", "reachable", "--out", "{tmp}"], "is a folder; give a .npz file in it"),
    (["targets", "library", "--out", "{tmp}/no/such/t.npz"], "no/such: no such folder"),
    (["replay"], "no recording given: sculptbot replay FILE"),
    (["eval", "sculpt", "--targets", "line", "line", "--seeds", "0", "--report", "{tmp}/es"],
     "error: --targets names line more than once"),
    (["eval", "sculpt", "--targets", "line", "--seeds", "0", "0", "--report", "{tmp}/es"],
     "error: --seeds names 0 more than once"),
    (["run", "planner", "--set", "samples=10", "--set", "samples=20"], "--set samples is given twice; give it once"),
    (["run", "planner", "--set", "options={a: [}"], "--set options: '{a: [}' is not a YAML value"),
    (["planner", "use", "cem", "--set", "samples=1", "--set", "samples=5"], "--set samples is given twice (1, then 5)"),
    (["replay", "x.mcap", "--rate", "-inf"], "--rate/-r: must be a number from 0.001 to 1000, got -inf"),
    (["replay", "x.mcap", "--delay", "-1e3"], "--delay/-d: must be a number from 0 to 60 s, got -1e3"),
    (["eval", "dynamics", "--json", "{tmp}/no/such/x.json"], "cannot write in"),
    (["train", "dynamics", "--export", "{tmp}", "--out", "{tmp}/r"], "is a folder; give the weights file's path"),
    (["train", "tokenizer", "--lr", "nan", "--out", "{tmp}/r"], "lr must be a finite number"),
    (["train", "dynamics", "--out", "README.md"], "--out README.md exists and is not a folder"),
    (["sculpt", "--target", "line", "--out", "README.md"], "argument --out: README.md exists and is not a folder"),
    (["demo", "--out", "README.md"], "argument --out: README.md exists and is not a folder"),
    (["sculpt", "--target", "line", "--out", "README.md/sub"], "--out README.md/sub: cannot write there (Not a "
                                                                "directory)"),
    (["demo", "--out", "README.md/sub"], "--out README.md/sub: cannot write there (Not a directory)"),
    (["eval", "sculpt", "--targets", "line", "--methods", "random/random-data", "--seeds", "0", "--report",
      "{tmp}/es", "--ray", "bogus://x"], "--ray bogus://x: Ray could not start or reach a cluster there"),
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


def test_files_of_the_wrong_kind_are_named_as_such(capsys, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("not a dataset")
    refused(capsys, "notes.txt exists and is not a dataset file \\(not an .npz archive\\)",
            ["collect", "random", "--in-process", "--out", str(notes)])
    refused(capsys, "holds demonstrations .*not fixed-length", ["collect", "random", "--in-process", "--grasps", "6",
                                                                   "--out", "data/demo.npz"])
    image = tmp_path / "launch.yaml"
    image.write_bytes(b"\x89PNG\r\n\x1a\n")
    refused(capsys, "launch.yaml: not a launch file \\(YAML text\\): byte 0 is not UTF-8", ["up", "--dry-run", str(image)])
    assert notes.read_text() == "not a dataset"


def test_record_keeps_an_existing_file_unless_told(capsys, tmp_path):
    old = tmp_path / "old.mcap"
    old.write_bytes(b"precious")
    refused(capsys, r"old.mcap exists \(8 bytes\): give a new -o, or --overwrite", ["record", "-o", str(old)])
    assert old.read_bytes() == b"precious"


def test_status_says_when_it_reached_nothing_at_all(capsys):
    from sculptbot.apps.cli import main
    from tests.conftest import free_port
    assert main(["status", "--robot", "nobody", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5"]) == 1
    err = capsys.readouterr().err
    assert "reached no router or peer in " in err and "[--mode peer; --connect tcp/127.0.0.1:" in err


def test_eval_dynamics_never_writes_its_json_over_one_of_its_inputs(tmp_path, capsys):
    import shutil
    data = tmp_path / "d.npz"
    shutil.copy("data/random.npz", data)
    before = data.read_bytes()
    rc, err = usage_error(capsys, ["eval", "dynamics", "--data", str(data), "--json", str(data)])
    assert rc == 2 and "is an input of this evaluation" in err and data.read_bytes() == before


def test_a_zenoh_config_files_endpoints_are_checked_as_the_flags_are(capsys, tmp_path):
    """A file's `connect: {endpoints: ["tcp/127.0.0.1:0"]}` was taken, where `--connect ...:0` is refused: the
    process then reached no router and said only that."""
    from tests.conftest import refused
    for endpoints, why in (('connect: {endpoints: ["tcp/127.0.0.1:0"]}', "connect/endpoints: 'tcp/127.0.0.1:0': "
                            "port 0 means"),
                           ('listen: {endpoints: ["bogus/10.0.0.2:7447"]}', "listen/endpoints: 'bogus/10.0.0.2:7447': "
                            "'bogus' is not a zenoh protocol")):
        (tmp_path / "z.json5").write_text("{" + endpoints + "}")
        line = refused(capsys, "sculptbot status: error: --config ", ["status", "--config", str(tmp_path / "z.json5")])
        assert why in line, line

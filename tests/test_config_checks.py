"""A service's config is refused before anything starts, naming the field: the franky backend's tolerances and
robot host, a camera named only by its launch entry, the model's CUDA device on a machine without one, numbers
with an exponent. Each passed `up --dry-run` (or `sculptbot run`) before and failed once the service ran, or
ran wrong. In process, no bus; `sculptbot up --dry-run` starts nothing."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from sculptbot.runtime.launch import check_services, load_launch
from services.arm.franky_backend import host_problem
from services.arm.service import ArmService
from services.camera.service import CameraService
from services.model.service import ModelService
from tests.conftest import free_port, refused, sculptbot_cmd

NO_GPU = not torch.cuda.is_available()


@pytest.mark.parametrize("values, expect", [
    ({"settle_tolerance_m": -0.001}, "settle_tolerance_m must be more than 0, got -0.001"),
    ({"reach_tolerance_m": 0.0}, "reach_tolerance_m must be more than 0, got 0.0"),
    ({"yaw_tolerance_deg": -3}, "yaw_tolerance_deg must be more than 0, got -3"),
    ({"reach_tolerance_m": float("nan")}, "reach_tolerance_m must be a finite number, got nan"),
    ({"reach_tolerance_m": 5}, "reach_tolerance_m must be at most 0.02, got 5"),   # millimetres
    ({"yaw_tolerance_deg": 90}, "yaw_tolerance_deg must be at most 45.0, got 90"),
    ({"settle_tolerance_m": 0.004, "reach_tolerance_m": 0.002},
     r"settle_tolerance_m \(0.004 m\) must be at most reach_tolerance_m \(0.002 m\)"),
    ({"fingertip_offset_m": 8}, r"fingertip_offset_m must be in \[-0.05, 0.1\] m"),
    ({"grasp_force": 600}, "grasp_force must be at most 140.0, got 600"),
    ({"poll_s": 0.5, "call_timeout_s": 0.2}, r"poll_s \(0.5 s\) must be shorter than call_timeout_s \(0.2 s\)"),
    ({"motion_timeout_s": 1000}, "motion_timeout_s must be at most 120.0, got 1000"),
    ({"host": ""}, "host '': the robot's FCI address is needed"),
    ({"host": "172.16.0.2:1337"}, "host '172.16.0.2:1337': the address alone, without a port"),
    ({"host": "[::1]:99999"}, r"host '\[::1\]:99999': the address alone, without a port or brackets"),
    ({"host": "http://172.16.0.2"}, "host 'http://172.16.0.2': the address alone, without a scheme or path"),
    ({"host": "172.16.0.2 "}, "host '172.16.0.2 ': an address holds no spaces"),
    ({"host": "300.1.1.1"}, "host '300.1.1.1': not an IP address"),
    ({"host": "robot!.lab"}, "host 'robot!.lab': neither an IP address nor a host name"),
])
def test_the_franky_backend_refuses_bad_tolerances_and_hosts_naming_the_key(values, expect):
    with pytest.raises(ValueError, match=r"^arm \(FrankyBackend\): config " + expect):
        ArmService.check_config({"backend": "franky", **values})


def test_good_robot_addresses_pass():
    for host in ("172.16.0.2", "127.0.0.2", "::1", "fe80::1", "franka-fr3.lab", "fr3_1", "localhost"):
        assert host_problem(host) is None, host
        assert ArmService.check_config({"host": host}).backend_config.host == host


def test_up_names_a_sim_camera_whose_launch_name_has_no_default_pose(tmp_path):
    """A camera without config `name` takes its entry's name (CameraService.__init__), and the sim camera's
    default pose is that camera's: an entry `cam5` used to pass every check and exit 2 once started."""
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent("""\
        robot: h2-checks
        router: false
        services:
          - {name: cam1, kind: camera, backend: sim}
          - {name: cam5, kind: camera, backend: sim, config: {trigger: true}}
          - {name: cam6, kind: camera, backend: sim, config: {pose_world_camera: [[1, 0, 0, 0.6], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]]}}
          - {name: cam7, kind: camera, backend: realsense}
    """))
    problems = check_services(load_launch(str(path)))
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{path}:5: service 'cam5': camera: config name not given, so it is the "
                                  "service's: name 'cam5': the sim camera has no default pose"), problems
    # `run` says the same at the same moment (before any bus), as before; a name given is checked as given.
    with pytest.raises(ValueError, match="name 'cam5': the sim camera has no default pose"):
        CameraService.from_config_dict({"backend": "sim"}, name="cam5")
    assert CameraService.check_config({"name": "cam0"}, name="cam5").name == "cam0"
    assert CameraService.check_config({}, name="cam2").name == "cam2"


def test_jpeg_quality_out_of_range_is_refused_even_before_jpeg_is_chosen():
    with pytest.raises(ValueError, match="jpeg_quality must be in 1..95, got 1000"):
        CameraService.check_config({"name": "cam0", "jpeg_quality": 1000})


def _no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_cuda_on_a_machine_without_it_is_a_config_error_naming_the_device_and_what_there_is(monkeypatch):
    _no_gpu(monkeypatch)
    for device in ("cuda", "cuda:1"):
        with pytest.raises(ValueError, match=rf"^model: config device {device}: torch sees no CUDA GPU here "
                                             r"\(torch .*\): this machine has its CPU only; use cpu or auto"):
            ModelService.from_config_dict({"device": device})
        # The form alone is the Config's (a config may be checked for another machine, `up --dry-run --machine`).
        assert ModelService.check_config({"device": device}).device == device
    for device in ("cpu", "auto"):
        assert ModelService.from_config_dict({"device": device}).config.device == device


def test_a_machine_with_the_gpu_takes_it_and_one_with_fewer_names_them(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i: "Test GPU")
    for device in ("cuda", "cuda:0"):
        assert ModelService.from_config_dict({"device": device}).config.device == device   # not started here
    with pytest.raises(ValueError, match=r"device cuda:1: this machine has 1 CUDA device\(s\): cuda:0 \(Test GPU\)"):
        ModelService.from_config_dict({"device": "cuda:1"})


def test_up_refuses_cuda_this_host_lacks_and_a_preview_of_another_machine_only_warns(tmp_path, capsys, monkeypatch):
    _no_gpu(monkeypatch)
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent(f"""\
        robot: h2-checks
        router: {{listen: [tcp/127.0.0.1:{free_port()}], machine: vision}}
        machines: {{vision: {{}}, arm: {{}}}}
        services:
          - {{name: model, kind: model, machine: vision, config: {{device: cuda}}}}
    """))
    refused(capsys, rf"^sculptbot up: error: {path}:5: service 'model': model: config device cuda: torch sees no CUDA GPU",
            ["up", "--dry-run", str(path)])
    from sculptbot.apps.cli import main
    assert main(["up", "--dry-run", str(path), "--machine", "vision"]) == 0   # vision may have the GPU
    out = capsys.readouterr()
    assert "sculptbot up: warning:" in out.err and "no CUDA GPU here" in out.err and "may have it" in out.err
    assert "run model --name model" in out.out


@pytest.mark.skipif(not NO_GPU, reason="torch sees a GPU here: the model would start")
def test_run_model_with_cuda_but_no_gpu_exits_2_before_it_serves():
    """Exit 2: a config error, which `up` does not restart (start() refused it with exit 1, restarted for ever)."""
    out = subprocess.run(sculptbot_cmd("run", "model", "--set", "device=cuda", "--robot", "h2-checks", "--mode",
                                       "client", "--connect", f"tcp/127.0.0.1:{free_port()}"),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith("sculptbot run: error: model: config device cuda: torch sees no CUDA GPU here"), out.stderr


def test_a_launch_file_and_set_read_numbers_with_an_exponent(tmp_path, capsys):
    """YAML 1.1 reads 1e3 and 1.0e12 as text: `timeout_s: 1e3` was refused as "got '1e3'". Launch files and
    `--set` read them as numbers, as YAML 1.2 does (config_types.yaml_value)."""
    path = tmp_path / "cell.yaml"
    path.write_text("robot: h2-checks\nrouter: false\nservices:\n"
                    "  - {name: cam0, kind: camera, config: {name: cam0, timeout_s: 1e1, stale_after_s: 2.5E+0}}\n")
    doc = load_launch(str(path))
    assert doc.services[0].config == {"name": "cam0", "timeout_s": 10.0, "stale_after_s": 2.5}
    assert check_services(doc) == []
    from sculptbot.apps.commands.core import parse_settings
    assert parse_settings(["timeout_s=1e-3", "fps=5E1", "name=1e3x", "width=640"]) == {
        "timeout_s": 0.001, "fps": 50.0, "name": "1e3x", "width": 640}
    # A whole-number field given 1e3 is a float there, and says so (no silent rounding).
    refused(capsys, r"config width must be a whole number, got 1000.0",
            ["run", "camera", "--set", "name=cam0", "--set", "width=1e3", "--robot", "h2-checks"])


# ------------------------------------------------------------------------------------------------------------
# Each of these passed `up --dry-run` and `run`, then failed at start, retried for ever, or ran wrong.

@pytest.mark.parametrize("kind, config, expect", [
    # A backend service's own ranges are named as every service's (they read "width must be at least 1").
    ("camera", {"name": "cam0", "width": 0}, "camera: config width must be at least 1, got 0"),
    ("camera", {"name": "cam0", "compression": "gif"}, r"camera: config compression 'gif': expected DEPTH\+COLOUR"),
    ("camera", {"name": "cam0", "backend": "realsense", "fps": 29.97},
     "camera: config fps must be a whole number for a RealSense device"),
    ("arm", {"x_range": [0.6, 0.5]}, r"arm: config x_range must be \[low, high\] with low < high"),
    # No sensible user means these; each bound is named.
    ("camera", {"name": "cam0", "fps": 1000}, "camera: config fps must be at most 300.0, got 1000"),
    ("camera", {"name": "cam0", "timeout_s": 1e9}, "camera: config timeout_s must be at most 60.0, got 1000000000.0"),
    ("camera", {"name": "cam0", "reopen_s": 86400}, "camera: config reopen_s must be at most 600.0, got 86400"),
    ("camera", {"name": "cam0", "stale_after_s": 1e6}, "camera: config stale_after_s must be at most 600.0"),
    ("planner", {"score_timeout_s": 1.0e12}, "planner: config score_timeout_s must be at most 600.0"),
    ("planner", {"max_grasps": 10**9}, "planner: config max_grasps must be at most 1000, got 1000000000"),
    ("world", {"threads": 100000}, "world: config threads must be at most 256, got 100000"),
    ("world", {"realtime": 1e9}, "world: config realtime must be at most 10.0, got 1000000000.0"),
    ("world", {"max_score_actions": 10**6}, "world: config max_score_actions must be at most 10000"),
    ("fusion", {"max_skew_s": 1e9}, "fusion: config max_skew_s must be at most 1.0, got 1000000000.0"),
    ("ticker", {"period_s": 1e-9}, "ticker: config period_s must be at least 0.001, got 1e-09"),
    ("ticker", {"period_s": 1e9}, "ticker: config period_s must be at most 3600.0"),
    # The world's simulated robot serves on robot_host, and the arm's franky host must name the same address.
    ("world", {"robot_host": ""}, "world: config robot_host '': an address is needed"),
    ("world", {"robot_host": "1.2.3.4:5"}, "world: config robot_host '1.2.3.4:5': the address alone, without a port"),
    ("world", {"robot_host": "300.1.1.1"}, "world: config robot_host '300.1.1.1': not an IP address"),
])
def test_a_bad_value_is_named_with_the_service_and_the_key(kind, config, expect):
    from sculptbot.runtime.service import service_kinds
    with pytest.raises(ValueError, match="^" + expect):
        service_kinds()[kind].load().check_config(config)


def test_the_bounds_leave_what_a_cell_uses():
    from sculptbot.runtime.example_services import Ticker
    from services.fusion.service import FusionService
    from services.planner.service import PlannerService
    from services.world.service import WorldService
    CameraService.check_config({"name": "cam0", "fps": 90, "timeout_s": 30, "reopen_s": 600})
    PlannerService.check_config({"max_grasps": 1000, "score_timeout_s": 600})
    for host in ("127.0.0.2", "127.3.4.5", "::1", "sim-robot"):
        assert WorldService.check_config({"robot_host": host, "threads": 2, "realtime": 2.0}).robot_host == host
    FusionService.check_config({"max_skew_s": 0.5})
    Ticker.check_config({"period_s": 0.001})


def test_run_names_a_recording_that_is_not_here_and_up_previews_it_as_another_machines(tmp_path, capsys):
    """A realsense camera whose `file:` is not there retried opening it for ever. The form alone is
    check_config's (a recording on the vision PC is checked from a laptop: tests/test_camera.py); `run` and
    `up` ask this machine."""
    absent = tmp_path / "played.db3"
    assert CameraService.check_config({"backend": "realsense", "file": str(absent)}).backend_config.file == str(absent)
    for file, why in ((absent, "no such file"), (tmp_path, "not a file here")):
        with pytest.raises(ValueError, match=f"^camera: config file {file}: {why}"):
            CameraService.from_config_dict({"name": "cam0", "backend": "realsense", "file": str(file)})
    absent.write_bytes(b"")   # there: its content is open()'s to judge, naming the file
    CameraService.checked_here(CameraService.check_config({"backend": "realsense", "file": str(absent)}))
    absent.unlink()
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent(f"""\
        robot: h6-checks
        router: {{listen: [tcp/127.0.0.1:{free_port()}], machine: vision}}
        machines: {{vision: {{}}}}
        services:
          - {{name: cam0, kind: camera, backend: realsense, machine: vision, config: {{file: {absent}}}}}
    """))
    refused(capsys, rf"^sculptbot up: error: {path}:5: service 'cam0': camera: config file {absent}: no such file",
            ["up", "--dry-run", str(path)])
    from sculptbot.apps.cli import main
    assert main(["up", "--dry-run", str(path), "--machine", "vision"]) == 0
    out = capsys.readouterr()
    assert f"warning: {path}:5: service 'cam0': camera: config file {absent}: no such file" in out.err


def test_an_arm_ledger_file_this_machine_cannot_keep_is_refused_naming_it(tmp_path):
    """A ledger_file that is a folder, or under a file, passed every check: the arm then served without it,
    so a repeated grasp id could run again after a restart."""
    from services.arm.service import ledger_file_problem
    (tmp_path / "a-file").write_text("")
    for ledger, expect in ((tmp_path, "a folder here, not a file"),
                           (f"{tmp_path}/new/", "a folder here, not a file"),
                           (tmp_path / "a-file" / "ledger.jsonl", f"its folder cannot be made here: {tmp_path}/a-file is a file")):
        with pytest.raises(ValueError, match=f"^arm: config ledger_file {ledger}: {expect}"):
            ArmService.from_config_dict({"host": "127.0.0.9", "ledger_file": str(ledger)})
        assert ArmService.check_config({"ledger_file": str(ledger)})   # the form: another machine may keep it
    # A file to be made, in a folder that is there or that the ledger makes (services/arm/ledger.py), is fine.
    for ledger in (tmp_path / "ledger.jsonl", tmp_path / "state" / "sculptbot" / "ledger.jsonl", "~/ledger.jsonl"):
        assert ledger_file_problem(str(ledger)) is None, ledger


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_an_arm_ledger_file_in_a_folder_this_user_cannot_write_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    with pytest.raises(ValueError, match=f"ledger_file {locked}/l.jsonl: folder {locked} is not writable here"):
        ArmService.from_config_dict({"host": "127.0.0.9", "ledger_file": str(locked / "l.jsonl")})
    kept = tmp_path / "kept.jsonl"   # a ledger left read-only: the first grasp's append would fail
    kept.write_text("")
    kept.chmod(0o444)
    with pytest.raises(ValueError, match=f"ledger_file {kept}: cannot be written here \\(read-only\\)"):
        ArmService.from_config_dict({"host": "127.0.0.9", "ledger_file": str(kept)})


def test_two_cameras_of_one_name_are_refused_naming_both_entries(tmp_path, capsys):
    """The second camera cam0 passed every check, was refused at start ("already publishes camera/cam0/frames")
    and restarted for ever. A camera without `name` is its entry's camera; one on another machine counts too."""
    path = tmp_path / "cell.yaml"
    path.write_text(textwrap.dedent(f"""\
        robot: h6-checks
        router: {{listen: [tcp/127.0.0.1:{free_port()}], machine: a}}
        machines: {{a: {{}}, b: {{}}}}
        services:
          - {{name: cam0, kind: camera, backend: sim, machine: a}}
          - {{name: cam1, kind: camera, backend: sim, machine: a}}
          - {{name: side, kind: camera, backend: sim, machine: b, config: {{name: cam0}}}}
    """))
    doc = load_launch(str(path))
    expect = (f"{path}:7: service 'side': camera: config name 'cam0': service 'cam0' ({path}:5) is camera 'cam0' "
              "too; the two would publish the same topics")
    for names in (None, {"cam0", "cam1"}, {"side"}):
        problems = check_services(doc, names)
        assert len(problems) == 1 and problems[0].startswith(expect), (names, problems)
    assert check_services(doc, {"cam1"}) == []   # neither of the two starts here
    refused(capsys, "^sculptbot up: error: " + expect.replace("(", r"\(").replace(")", r"\)"),
            ["up", "--dry-run", str(path), "--machine", "a"])


def test_a_refused_args_flag_names_the_file_and_line(tmp_path, capsys):
    path = tmp_path / "cell.yaml"
    path.write_text(f"robot: h6-checks\nrouter: tcp/127.0.0.1:{free_port()}\nservices:\n"
                    "  - {name: t, kind: ticker}\n  - {name: a, kind: adder, args: [--bogus]}\n")
    refused(capsys, rf"^sculptbot up: error: {path}:5: service 'a': its command line is refused: sculptbot: error: "
                    "unrecognized arguments: --bogus", ["up", "--dry-run", str(path)])


@pytest.mark.skipif(not NO_GPU, reason="torch sees a GPU here: cuda is not refused")
def test_a_cuda_model_is_checked_without_torch_in_the_checking_process(tmp_path):
    """`up` checks a CUDA model's device before starting it; a supervisor that imported torch for that would
    carry it for the cell's whole life. The check asks a child Python (device.unavailable_here), from any
    working directory."""
    code = textwrap.dedent("""
        import sys
        from services.model.service import ModelService
        try:
            ModelService.from_config_dict({"device": "cuda"})
        except ValueError as exc:
            print(exc)
        print("torch imported:", "torch" in sys.modules)
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert done.returncode == 0, done.stderr
    assert "model: config device cuda: torch sees no CUDA GPU here" in done.stdout, done.stdout
    assert "torch imported: False" in done.stdout, done.stdout


def test_a_preview_of_another_machine_only_warns_of_a_command_line_file_not_here(tmp_path, capsys):
    """A router's zenoh `config:` file (or a service's `args: [--config F]`) may exist only on the machine that
    runs it: `up --dry-run --machine M` warns of it; a run on this host refuses it."""
    path = tmp_path / "cell.yaml"
    absent = tmp_path / "lab-only.json5"
    path.write_text(textwrap.dedent(f"""\
        robot: h2-files
        router: {{listen: [tcp/127.0.0.1:{free_port()}], machine: vision, config: {absent}}}
        machines: {{vision: {{}}}}
        services:
          - {{name: ticker, kind: ticker, machine: vision}}
    """))
    refused(capsys, rf"^sculptbot up: error: {path}:2: router: its command line is refused: .*{absent}: no such file",
            ["up", "--dry-run", str(path)])
    from sculptbot.apps.cli import main
    assert main(["up", "--dry-run", str(path), "--machine", "vision"]) == 0
    out = capsys.readouterr()
    assert f"{absent}: no such file (on this host; machine 'vision' may have it)" in out.err, out.err

"""`sculptbot collect random --in-process`: random trajectories on in-process cells, sharded, resumable, and
read back as one dataset; odd trajectories start from already sculpted clay."""
from __future__ import annotations

import os

import numpy as np
import pytest

from sculptbot.apps.cli import main
from services.model import dataset as ds
from tests.conftest import refused

pytestmark = pytest.mark.slow


def test_in_process_collection_shards_resumes_and_loads_as_one_dataset(tmp_path):
    out = tmp_path / "random"
    args = ["collect", "random", "--in-process", "--trajectories", "2", "--grasps", "1", "--warmup", "1",
            "--shard-trajectories", "1", "--half", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir() if not p.name.endswith(".lock")) == ["shard-000.npz", "shard-001.npz"]
    with np.load(out / "shard-000.npz") as z:
        assert z["states"].dtype == np.float16 and z["states"].shape == (1, 2048, 3)
    data = ds.load(out)
    assert len(data) == 2 and data.states.dtype == np.float32 and data.trajectory.tolist() == [0, 1]
    assert ds.actions_in_range(data.actions).all()
    # Trajectory 0 starts at the cylinder, trajectory 1 after one unrecorded grasp: different clay.
    from sculptbot.interfaces.chamfer import chamfer_scaled
    assert chamfer_scaled(data.gt_states[0], data.gt_states[1]) > 1e-5
    before = (out / "shard-001.npz").stat().st_mtime_ns
    assert main(args) == 0                              # resumed: nothing left, nothing rewritten
    assert (out / "shard-001.npz").stat().st_mtime_ns == before


def test_a_resume_is_refused_when_its_settings_differ_or_its_shards_are_busy(tmp_path, capsys):
    """The run's settings are stored in each file and a resume with others is refused, naming each with both
    values (how many trajectories and --first-trajectory only pick which trajectories, not what they are);
    another --shard-trajectories would store trajectories twice; a shard another job writes is refused,
    naming that job, while other shards of the folder stay free (two processes side by side)."""
    from sculptbot.runtime.output_lock import OutputLock
    out = tmp_path / "random"
    base = ["collect", "random", "--in-process", "--grasps", "1", "--seed", "1", "--out", str(out), "--no-progress"]
    assert main(base + ["--trajectories", "2", "--shard-trajectories", "1"]) == 0
    before = [(out / n).read_bytes() for n in ("shard-000.npz", "shard-001.npz")]
    capsys.readouterr()
    line = refused(capsys, "shard-000.npz was collected with other settings: ",
                   base + ["--trajectories", "3", "--shard-trajectories", "1", "--seed", "99", "--sampler", "rim",
                           "--half", "--warmup", "3", "--fidelity", "default"])
    for said in ("--fidelity fast in the file, default now", "--half off in the file, on now",
                 "--sampler uniform in the file, rim now", "--seed 1 in the file, 99 now",
                 "--warmup 0 in the file, 3 now"):
        assert said in line, line
    refused(capsys, "shard-000.npz was collected with other settings: --shard-trajectories 1 in the file, 2 now",
            base + ["--trajectories", "6", "--shard-trajectories", "2"])
    refused(capsys, "--shard-trajectories 1 in the file, 3 now",        # shards outside the span count too
            base + ["--first-trajectory", "3", "--trajectories", "6", "--shard-trajectories", "3"])
    assert [(out / n).read_bytes() for n in ("shard-000.npz", "shard-001.npz")] == before
    assert sorted(p.name for p in out.glob("*.npz")) == ["shard-000.npz", "shard-001.npz"]
    for more in (["--trajectories", "1"], ["--first-trajectory", "1", "--trajectories", "2"]):
        assert main(base + more + ["--shard-trajectories", "1"]) == 0   # nothing left to collect: accepted
    with OutputLock(str(out / "shard-000.npz"), "collect random"):
        refused(capsys, r"collect random: .*shard-000.npz is being written by collect random \(pid \d+\)",
                base + ["--trajectories", "2", "--shard-trajectories", "1"])
        assert main(base + ["--first-trajectory", "1", "--trajectories", "2", "--shard-trajectories", "1"]) == 0
    single = tmp_path / "one.npz"
    with OutputLock(str(single), "collect random"):
        refused(capsys, "one.npz is being written by", ["collect", "random", "--in-process", "--out", str(single)])
    assert not single.exists()


def test_rim_sampler_records_grasps_on_the_observed_outline(tmp_path):
    """--sampler rim: every recorded grasp is centred inside the observed clay's outline, within the rim band
    (services/planner/samplers.py), where uniform grasps often miss the clay altogether."""
    out = tmp_path / "rim.npz"
    assert main(["collect", "random", "--in-process", "--trajectories", "1", "--grasps", "8", "--sampler", "rim",
                 "--seed", "4", "--out", str(out), "--no-progress"]) == 0
    data = ds.load(out)
    assert len(data) == 8
    for state, action in zip(data.states, data.actions):
        rel, at = state[:, :2] - state[:, :2].mean(0), action[:2] - state[:, :2].mean(0)
        turn = np.abs((np.arctan2(rel[:, 1], rel[:, 0]) - np.arctan2(at[1], at[0]) + np.pi) % (2 * np.pi) - np.pi)
        outline = np.hypot(*rel[turn < np.radians(5)].T).max()      # the clay's radius in the grasp's direction
        assert outline - 0.023 <= np.hypot(*at) <= outline + 1e-3, (np.hypot(*at), outline)
    with pytest.raises(SystemExit):
        main(["collect", "random", "--in-process", "--sampler", "edge", "--out", str(tmp_path / "x.npz")])


def test_extent_sampler_records_full_height_squeezes_toward_a_turned_library_footprint(tmp_path):
    """--sampler extent: each trajectory squeezes toward one library footprint turned and shrunk at random
    (collect.squeeze_target). Its first recorded grasp, and at least half of them, are squeezes: requested
    with the fingertips 1-7 mm above the stage (a uniform z lands there 1 time in 10), centred within 2 cm
    of the stage centre and closing to 0.9-1.05 of the footprint's width along their yaw (at most 5 cm),
    where uniform grasps are requested at any height and width anywhere in the ranges.
    (Once the clay fits the footprint's widths everywhere, random shooting's draws stand in: samplers.extent.)"""
    from sculptbot.apps.commands.collect import squeeze_target
    from services.planner.targets import STAGE_CENTRE, STAGE_TOP, library_names, load_target
    turned = squeeze_target(np.random.default_rng([4, 0]))
    radii = np.hypot(*(turned[:, :2] - STAGE_CENTRE).T)
    shapes = [np.hypot(*(load_target(n)[:, :2] - STAGE_CENTRE).T) for n in library_names()]
    scales = [np.median(radii / np.maximum(r, 1e-9)) for r in shapes]
    assert any(np.allclose(radii, k * r, atol=1e-5) and 0.5 <= k <= 0.8 for k, r in zip(scales, shapes))
    assert np.allclose(turned[:, 2], load_target(library_names()[int(np.argmin(
        [np.abs(radii - k * r).max() for k, r in zip(scales, shapes)]))])[:, 2])   # heights kept
    out = tmp_path / "extent.npz"
    assert main(["collect", "random", "--in-process", "--trajectories", "1", "--grasps", "4", "--sampler",
                 "extent", "--seed", "4", "--out", str(out), "--no-progress"]) == 0
    data = ds.load(out)
    assert len(data) == 4 and ds.actions_in_range(data.actions).all()
    with np.load(out) as z:
        requested = z["requested"]
    squeeze = (requested[:, 2] >= STAGE_TOP + 0.001 - 1e-9) & (requested[:, 2] <= STAGE_TOP + 0.007 + 1e-9)
    assert squeeze[0] and squeeze.sum() >= 2, requested     # the start cylinder is wider than the footprint
    assert (np.hypot(*(requested[squeeze, :2] - STAGE_CENTRE).T) < 0.02).all(), requested
    for _, _, _, yaw, d in requested[squeeze]:   # each closes to the footprint's width along its own yaw
        lo, hi = np.percentile(turned[:, :2] @ [np.cos(np.radians(yaw)), np.sin(np.radians(yaw))], [1, 99])
        assert min(0.9 * (hi - lo), 0.05) - 1e-6 <= d <= min(1.05 * (hi - lo), 0.05) + 1e-6, (d, hi - lo)


def test_on_policy_data_from_the_learned_planner_aggregates_with_another_dataset(tmp_path, capsys):
    """DAgger-style: `collect demo --planner NAME --weights MODEL` runs the learned planner itself (its stop
    rule with --stop), numbering trajectories after another dataset's; `dataset.load("A,B")` trains on both."""
    random_dir, onpolicy = tmp_path / "random", tmp_path / "onpolicy.npz"
    assert main(["collect", "random", "--in-process", "--trajectories", "1", "--grasps", "1", "--warmup", "0",
                 "--shard-trajectories", "1", "--fidelity", "fast", "--out", str(random_dir), "--no-progress"]) == 0
    assert main(["collect", "demo", "--planner", "random", "--planner-options", '{"samples": 200}',
                 "--weights", "services/model/weights/dynamics_approx.pt", "--shapes", "X", "--per-shape", "1",
                 "--max-grasps", "1", "--first-trajectory", "100", "--fidelity", "fast", "--out", str(onpolicy),
                 "--no-progress"]) == 0
    mine = ds.load(onpolicy)
    assert mine.trajectory.tolist() == [100] and ds.actions_in_range(mine.actions).all()
    both = ds.load(f"{random_dir},{onpolicy}")
    assert len(both) == 2 and both.trajectory.tolist() == [0, 100]
    with pytest.raises(ValueError, match="appear in more than one dataset"):
        ds.load(f"{onpolicy},{onpolicy}")
    refused(capsys, "--weights", ["collect", "demo", "--planner", "cem", "--out", str(tmp_path / "x.npz")])


DEMO = ["collect", "demo", "--max-grasps", "1", "--samples", "2", "--fidelity", "fast", "--no-progress"]


def _demo_file(path, argv: list[str], targets: dict[int, str]) -> None:
    """A demonstration file as `collect demo ARGV` would have written it (its settings), holding one
    transition per trajectory toward targets[trajectory]; made by hand, so no planner runs."""
    from sculptbot.apps.cli import build_parser
    from sculptbot.apps.commands.collect_demo import DEMO_FIELDS, demo_settings
    from sculptbot.apps.dataset_file import DatasetFile
    f = DatasetFile(str(path), None, DEMO_FIELDS, settings=demo_settings(build_parser("collect").parse_args(argv),
                                                                         None))
    cloud = np.zeros((2048, 3), np.float32)
    for t, target in targets.items():
        f.add([{"states": cloud, "next_states": cloud, "actions": np.zeros(5), "requested": np.zeros(5),
                "trajectory": np.int32(t), "step": np.int32(0), "gt_states": cloud, "gt_next": cloud,
                "target": target}],
              {"trajectory": t, "target": target, "grasps": 1, "initial_cd": 0.0, "final_cd": 0.0,
               "stop": "max_grasps", "seconds": 0.0})


def test_a_demo_resume_is_refused_when_its_settings_or_targets_differ(tmp_path, capsys):
    """collect demo stores its settings (planner, options, weights, stop, seed, fidelity, samples,
    max-grasps, jitter, first-trajectory) and refuses a resume with others, naming each; a trajectory whose
    target these --shapes would change is refused before anything is counted or run. A file made before
    collections recorded their settings (data/demo.npz) is refused too, and is left as it was."""
    out = tmp_path / "demo.npz"
    made = DEMO + ["--shapes", "X", "line", "--per-shape", "1", "--first-trajectory", "101", "--out", str(out)]
    _demo_file(out, made, {101: "X", 102: "line"})
    assert main(made) == 0 and "2 of 2 trajectories already" in capsys.readouterr().out   # the same: resumed
    line = refused(capsys, "demo.npz was collected with other settings: ",
                   made + ["--seed", "3", "--stop", "--samples", "4", "--max-grasps", "2", "--fidelity", "default",
                           "--first-trajectory", "0"])
    for said in ("--first-trajectory 101 in the file, 0 now", "--fidelity fast in the file, default now",
                 "--max-grasps 1 in the file, 2 now", "--samples 2 in the file, 4 now", "--seed 0 in the file, 3 now",
                 "--stop off in the file, on now"):
        assert said in line, line
    refused(capsys, "--planner oracle in the file, random now; --planner-options none in the file, "
                    r'\{"samples": 200\} now; --samples 2 in the file, none now; --weights none in the file, '
                    "services/model/weights/dynamics_approx.pt now",
            made + ["--planner", "random", "--planner-options", '{"samples": 200}',
                    "--weights", "services/model/weights/dynamics_approx.pt"])
    capsys.readouterr()
    assert main(made[:made.index("--shapes")] + ["--shapes", "X", "T", "--per-shape", "1", "--first-trajectory",
                                                 "101", "--out", str(out)]) == 2
    said = capsys.readouterr()
    assert said.err.strip() == (f"sculptbot collect demo: error: {out} has trajectory 102 toward 'line', but these "
                                "--shapes would aim it at 'T': use the same --shapes or another --out"), said.err
    assert "already" not in said.out
    before = os.stat("data/demo.npz").st_mtime_ns
    refused(capsys, "data/demo.npz was written before collections recorded their settings",
            ["collect", "demo", "--per-shape", "3", "--max-grasps", "6", "--out", "data/demo.npz"])
    assert os.stat("data/demo.npz").st_mtime_ns == before
    from sculptbot.runtime.output_lock import OutputLock
    with OutputLock(str(out), "collect demo"):
        refused(capsys, r"collect demo: .*demo.npz is being written by collect demo \(pid \d+\)", made)


def test_collect_launch_cells_take_loopback_addresses_whose_libfranka_ports_are_free(tmp_path):
    """Two `collect --launch --cells N` side by side (copies of one launch file, other router ports) gave
    their simulated robots the same fixed addresses: the cells now take addresses free at the start."""
    import socket

    import yaml

    from sculptbot.apps.commands.collect import _cell_launch_files
    from sculptbot.interfaces.cell import LIBFRANKA_PORTS
    launch = tmp_path / "cell.yaml"
    launch.write_text(yaml.safe_dump({"robot": "c", "router": {"listen": ["tcp/127.0.0.1:7999"]}, "services": [
        {"kind": "world"}, {"kind": "arm", "config": {"backend": "franky"}}]}))
    with socket.socket() as taken:   # a running collection's first cell robot
        taken.bind(("127.0.10.2", LIBFRANKA_PORTS[0]))
        taken.listen()
        files = _cell_launch_files(str(launch), 2, str(tmp_path))
    hosts = []
    for robot, path in files:
        spec = yaml.safe_load(open(path))
        world, arm = (e["config"] for e in spec["services"])
        assert world["robot_host"] == arm["host"] and spec["robot"] == robot
        hosts.append(world["robot_host"])
    assert "127.0.10.2" not in hosts and len(set(hosts)) == 2 and [r for r, _ in files] == ["c-0", "c-1"]

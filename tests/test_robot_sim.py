"""The world's simulated FR3 (services/world/robot.py), driven by the real franky client over libfranka's
protocol on a loopback address: read-outs follow the robot, the squeeze detector fires once per close with
MuJoCo's numbers, the gripper hold delays the gripper's reply, an injected reflex reaches the client."""
from __future__ import annotations

import time

import numpy as np
import pytest

from services.arm.backend import yaw_to_quat_xyzw
from services.world.robot import SimRobot, _SqueezeDetector

franky = pytest.importorskip("franky")


@pytest.fixture(scope="module")
def sim():
    robot = SimRobot(host=None, realtime=0.0)  # None: a random free 127.x.y.z; 0: as fast as the CPU allows
    robot.start()
    yield robot
    robot.stop()


@pytest.fixture(scope="module")
def client(sim):
    robot = franky.Robot(sim.address, relative_dynamics_factor=0.6, realtime_config=franky.RealtimeConfig.Ignore)
    # franky's end effector = the fingertip centre at the fingertip bottoms, as the arm service sets it.
    robot.set_ee(franky.Affine([0.0, 0.0, sim.fingertip_offset]).matrix.flatten(order="F").tolist())
    gripper = franky.Gripper(sim.address)
    yield robot, gripper
    del robot, gripper


def move(robot, position, yaw_deg):
    target = franky.Affine(np.asarray(position, float), yaw_to_quat_xyzw(yaw_deg))
    robot.move(franky.CartesianMotion(target, franky.ReferenceType.Absolute))


def settled(sim, position, tol=0.001, timeout=10.0):
    """The MuJoCo arm trails the commanded trajectory; wait until the fingertips arrive."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = sim.readout()
        if np.linalg.norm(r.tip - position) < tol:
            return r
        time.sleep(0.05)
    return sim.readout()


def measured_tip(robot):
    return np.array(robot.model.pose(franky.Frame.EndEffector, robot.state).translation).reshape(3)


def test_squeeze_detector_fires_once_per_close():
    det = _SqueezeDetector(min_travel=0.005, rest_eps=1e-5, rest_steps=3)
    widths = [0.08] * 3 + list(np.linspace(0.08, 0.02, 10)) + [0.02] * 10  # close, rest
    widths += [0.02] * 5 + list(np.linspace(0.02, 0.08, 5)) + [0.08] * 5  # rest, reopen
    widths += list(np.linspace(0.08, 0.078, 5)) + [0.078] * 5  # a 2 mm twitch is no squeeze
    widths += [0.07, 0.072, 0.075, 0.079] + [0.079] * 10  # nor is a jolt that springs back open
    widths += list(np.linspace(0.078, 0.01, 10)) + [0.01] * 10  # second close
    creep = 0.03 - 5e-5 * np.arange(6)  # roughly at rest (50 um/step), reopened before a strict rest
    widths += [0.08] * 3 + list(np.linspace(0.08, 0.03, 5)) + list(creep) + list(np.linspace(0.03, 0.08, 5))
    fired = [i for i, w in enumerate(widths) if det.step(w)]
    assert len(fired) == 3
    assert widths[fired[0]] == pytest.approx(0.02) and widths[fired[1]] == pytest.approx(0.01)
    assert fired[2] == len(widths) - 5 and widths[fired[2] - 1] == pytest.approx(0.03, abs=3e-4)  # on reopening


def test_readouts_follow_the_arm(sim, client):
    robot, _ = client
    assert sim.fingertip_offset == pytest.approx(0.008, abs=0.0005)  # the stock FR3 pads, below the TCP
    for position, yaw in (([0.6, 0.0, 0.30], 0.0), ([0.57, 0.025, 0.24], 45.0), ([0.62, -0.02, 0.26], -70.0)):
        move(robot, position, yaw)
        r = settled(sim, np.array(position))
        assert np.linalg.norm(r.tip - position) < 0.003, (position, r.tip)
        assert abs(r.yaw_deg - yaw) < 1.0, (yaw, r.yaw_deg)
        assert np.linalg.norm(r.tip - measured_tip(robot)) < 0.002  # MuJoCo geometry agrees with libfranka's model


def test_gripper_width_and_one_squeeze_per_close(sim, client):
    robot, gripper = client
    move(robot, [0.6, 0.0, 0.28], 30.0)
    settled(sim, np.array([0.6, 0.0, 0.28]))
    assert gripper.move(0.07, 0.2)
    time.sleep(0.1)
    assert abs(sim.readout().width - gripper.width) < 0.001
    before = len(sim.squeezes())
    for target in (0.03, 0.012):
        assert gripper.grasp(target, 0.2, 60.0, 1.0, 1.0)
        ev = sim.wait_squeeze(before + 1, timeout=5.0)
        assert ev is not None and ev.index == before + 1
        r = sim.readout()
        assert abs(ev.width - gripper.width) < 0.001 and abs(ev.width - target) < 0.003
        assert np.linalg.norm(ev.executed[:3] - r.tip) < 0.001  # the executed pose, from MuJoCo
        assert np.linalg.norm(ev.executed[:3] - [0.6, 0.0, 0.28]) < 0.003 and abs(ev.yaw_deg - 30.0) < 1.0
        assert gripper.move(0.07, 0.2)  # opening fires nothing
        before += 1
    time.sleep(0.2)
    assert len(sim.squeezes()) == before


def test_hold_delays_the_gripper_reply_until_release(sim, client):
    _, gripper = client
    released_at = {}

    def squeeze_clay(ev):  # what the world does: simulate the clay, then let the gripper finish
        time.sleep(1.0)
        released_at["t"] = time.monotonic()
        ev.release()
    sim.on_squeeze, sim.hold_gripper = squeeze_clay, True
    try:
        n = len(sim.squeezes())
        assert gripper.grasp(0.02, 0.2, 60.0, 1.0, 1.0)
        replied = time.monotonic()
        ev = sim.squeezes()[n]
        assert ev.held and ev.released and replied >= released_at["t"]
        assert gripper.move(0.07, 0.2)
    finally:
        sim.on_squeeze, sim.hold_gripper = None, False


def test_injected_reflex_raises_in_the_client_and_recovers(sim, client):
    robot, _ = client
    start = sim.readout().tip
    sim.inject_reflex()
    with pytest.raises(franky.ControlException, match="reflex"):
        move(robot, [0.6, 0.0, 0.32], 0.0)
    assert robot.recover_from_errors()
    move(robot, [0.6, 0.0, 0.32], 0.0)
    assert np.linalg.norm(settled(sim, np.array([0.6, 0.0, 0.32])).tip - [0.6, 0.0, 0.32]) < 0.003
    assert np.linalg.norm(start - [0.6, 0.0, 0.32]) > 0.01  # it really moved after the recovery


def test_a_second_simulator_needs_its_own_address(sim):
    other = SimRobot(host=sim.address)
    with pytest.raises(OSError, match="another simulator"):
        other.start()

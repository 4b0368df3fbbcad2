"""The robot bridge node in its own process, driven by a chunk publisher in another."""

from __future__ import annotations

import json
import sys

import numpy as np

from conftest import TESTS, run_hirobot
from hirobot_bringup.launcher import executable_path

BRIDGE = [executable_path("hirobot_sim", "robot_bridge"), "--ros-args", "-p", "domain:=table_bussing",
          "-p", "seed:=0", "-p", "chunk_timeout:=0.5"]


def j1_between(samples, t_from, t_to):
    return np.array([q[0] for t, q in samples if t_from <= t < t_to])


def test_bridge_executes_switches_holds_and_survives_bad_chunks(spawn):
    bridge = spawn(BRIDGE, "bridge")
    bridge.wait_for("episode: table_bussing seed 0")
    driver = spawn([sys.executable, str(TESTS / "chunk_driver.py")], "driver")
    assert driver.wait(60) == 0, driver.text()
    run = json.loads(driver.text().strip().splitlines()[-1])
    samples = run["samples"]
    start = samples[0][1][0]
    # chunk A: joint 1 rises along the sweep
    during_a = j1_between(samples, 0.25, 0.5)
    assert during_a.min() > start + 0.05, during_a
    # chunk B arrives at 0.5 s and takes over at once: joint 1 heads for -0.4 and gets there
    assert j1_between(samples, 0.7, 0.8).max() < during_a.max()
    settled = j1_between(samples, 1.2, 1.5)
    assert abs(settled.mean() + 0.4) < 0.05, settled
    # nothing valid after B (ends at 1.5 s, timeout 0.5 s): the arm holds where it is
    held = j1_between(samples, 2.1, 3.0)
    assert len(held) > 30 and np.ptp(held) < 0.01 and abs(held.mean() + 0.4) < 0.05
    # malformed chunks are rejected with a reason; the bridge keeps publishing and does not move
    after = j1_between(samples, 3.1, 3.6)
    assert len(after) > 15 and np.ptp(after) < 0.01
    bridge.wait_for("rejected action chunk for 'nan': non-finite action value at row 3, dim 2")
    bridge.wait_for("rejected action chunk for 'wrong_dim': action_dim 14 but this robot takes 7-D actions")
    bridge.wait_for("rejected action chunk for 'wrong_size': data has 13 values, expected horizon x action_dim = 70")
    assert bridge.popen.poll() is None
    # the joint states carry the gripper's object detection as its effort: nothing held here
    assert [(list(names), list(efforts)) for names, efforts in run["grips"]] == \
        [(["j1", "j2", "j3", "j4", "j5", "j6", "gripper"], [0.0] * 7)], run["grips"]


def test_reset_service_switches_episodes_and_refuses_bad_ones(spawn):
    bridge = spawn(BRIDGE, "bridge")
    bridge.wait_for("episode: table_bussing seed 0")
    ok = run_hirobot("reset", "--domain", "sandwich", "--seed", "2", "--task", "vegetarian")
    assert ok.returncode == 0 and "sandwich seed 2, task vegetarian: make a vegetarian sandwich" in ok.stdout, ok.stderr
    bridge.wait_for("episode: sandwich seed 2")
    bad = run_hirobot("reset", "--domain", "sandwich", "--task", "juggle")
    assert bad.returncode == 2 and "unknown sandwich task 'juggle'" in bad.stderr
    assert bridge.popen.poll() is None


def test_bridge_reports_bad_parameters(tmp_path):
    import subprocess

    bad = subprocess.run([*map(str, BRIDGE[:2]), "-p", "domain:=kitchen"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown domain 'kitchen'" in bad.stdout + bad.stderr


def test_gripper_holding_reads_joint_efforts():
    from hirobot_common.ros_util import gripper_holding

    names = ["j1", "j2", "gripper"]
    assert gripper_holding(names, [0.0, 0.0, 1.0]) is True
    assert gripper_holding(names, [3.0, 2.0, 0.0]) is False  # arm joints' efforts are not grips
    assert gripper_holding(["l_gripper", "r_gripper"], [0.0, 1.0]) is True
    assert gripper_holding(names, []) is None  # a driver that reports no efforts
    assert gripper_holding(names, [0.0, 1.0]) is None  # efforts that do not match the names
    assert gripper_holding(names, [0.0, 0.0, float("nan")]) is None
    assert gripper_holding(["j1"], [1.0]) is None  # no gripper joint

"""The live demo end to end on a short script, its interjection spoken: the whole graph in real
processes, speech to text included, and the bag, the video and the summary it leaves behind."""

from __future__ import annotations

import json

from conftest import run_hirobot
from hirobot_common.bag import BagReader


def test_that_s_not_trash_waits_until_the_robot_holds_something_that_is_not_trash():
    """The script's "that's not trash" is cued: said once the gripper holds what the robot last picked
    and that is a dish or utensil (the catalog's category), or CUE_WAIT_S after its time at the latest."""
    from types import SimpleNamespace

    from hirobot_bringup.demo import CUE_WAIT_S, SCRIPTS, Director, picked_category

    assert picked_category("table_bussing", "pick up the blue plastic cup") == "dish"
    assert picked_category("table_bussing", "pick up the brown paper cup") == "trash"
    assert picked_category("table_bussing", "go back to home position") is None
    line = next(line for line in SCRIPTS["table_bussing"] if line[2] == "that's not trash")
    robot = SimpleNamespace(domain="table_bussing", holding=True, last_pick="pick up the blue plastic cup")
    assert not Director.cue_met(robot, line, line[0] - 0.1)        # not before its time
    assert Director.cue_met(robot, line, line[0])                  # holding a dish
    robot.last_pick = "pick up the beige paper cup"
    assert not Director.cue_met(robot, line, line[0] + 1)          # holding trash
    robot.holding, robot.last_pick = False, "pick up the black spoon"
    assert not Director.cue_met(robot, line, line[0] + 1)          # reaching, not holding
    assert Director.cue_met(robot, line, line[0] + CUE_WAIT_S)     # waited long enough
    assert Director.cue_met(robot, SCRIPTS["table_bussing"][0], 1.0)  # an uncued line: its time


def test_demo_runs_end_to_end_and_leaves_bag_video_and_summary(tmp_path):
    import cv2

    out = tmp_path / "demo"
    # the interjection (12-22 s, cued) is spoken: espeak-ng audio -> speech_to_text -> high level
    result = run_hirobot("demo", "--spoken", "--seconds", "28", "--out", str(out), timeout=400)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "task progress" in result.stdout and "commands issued" in result.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["commands_issued"] and summary["task_progress"] is not None
    assert summary["robot_said"], summary                     # it answered the prompt
    assert summary["robot_heard"] == ["that's not trash"], summary
    assert len(summary["user_to_command_latency_ms"]) >= 2, summary  # replanned on the prompt and on what it heard
    video = cv2.VideoCapture(str(out / "demo.mp4"))
    frames = 0
    while video.read()[0]:
        frames += 1
    assert frames >= 220, frames                              # 10 fps for 28 s
    topics = {m.topic for m in BagReader(out / "bag").messages()}
    assert {"/hirobot/command", "/hirobot/prompt", "/hirobot/interjection", "/hirobot/utterance",
            "/hirobot/action_chunk", "/hirobot/joint_states", "/hirobot/audio/in", "/hirobot/audio/out"} <= topics, topics
    assert list((out / "speech").glob("*.wav")), "the robot's words were not spoken"

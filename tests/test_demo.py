"""The live demo end to end on a short script, its interjection spoken: the whole graph in real
processes, speech to text included, and the bag, the video and the summary it leaves behind."""

from __future__ import annotations

import json

from conftest import run_hirobot
from hirobot_common.bag import BagReader


def test_demo_runs_end_to_end_and_leaves_bag_video_and_summary(tmp_path):
    import cv2

    out = tmp_path / "demo"
    # the interjection at 14 s is spoken: espeak-ng audio -> speech_to_text -> high level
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

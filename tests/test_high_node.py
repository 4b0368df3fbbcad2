"""The high-level node in its own process, with the real robot bridge's camera and the shipped
checkpoint: immediate replanning on user words, the 1 s cadence, the utterance split, bad input."""

from __future__ import annotations

import json
import os
import pathlib
import time

from conftest import peer, run_hirobot
from hirobot_bringup.launcher import executable_path

from hirobot_high.pgen import CLARIFY

ROOT = pathlib.Path(os.environ.get("HIROBOT_ROOT", pathlib.Path(__file__).parents[1]))
CHECKPOINT = ROOT / "checkpoints" / "high"
BRIDGE = [executable_path("hirobot_sim", "robot_bridge"), "--ros-args", "-p", "domain:=table_bussing", "-p", "seed:=1004"]
INTERJECTION, PERIODIC, PROMPT = 1, 0, 2


def rows(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def wait_rows(path, pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = [r for r in rows(path) if pred(r)]
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"nothing matching in {path}: {rows(path)[-5:]}")


def start_graph(spawn, tmp_path):
    spawn(BRIDGE, "bridge").wait_for("episode: table_bussing")
    high = spawn([executable_path("hirobot_high", "high_level"), "--ros-args", "-p", f"checkpoint:={CHECKPOINT}",
                  "-p", "domain:=table_bussing"], "high")
    high.wait_for("high level ready", timeout=60)
    outs = {}
    for name, topic, type_name, publishers in (("commands", "/hirobot/command", "hirobot_msgs/msg/Command", 1),
                                               ("utterances", "/hirobot/utterance", "hirobot_msgs/msg/Utterance", 1),
                                               ("heard", "/hirobot/interjection", "std_msgs/msg/String", 0)):
        outs[name] = tmp_path / f"{name}.jsonl"
        spawn(peer("listen", "--topic", topic, "--type", type_name, "--out", outs[name], "--publishers", str(publishers)),
              name).wait_for("READY")
    return high, outs


def test_replans_at_once_on_an_interjection_and_every_second_otherwise(spawn, tmp_path):
    high, out = start_graph(spawn, tmp_path)
    assert run_hirobot("prompt", "--expect", "1", "please clear this whole table").returncode == 0
    first = wait_rows(out["commands"], lambda r: r["trigger"] == PROMPT)[0]
    assert first["user_text"] == "please clear this whole table"
    # the utterance goes out on its own topic; the low level's Command carries none
    said = wait_rows(out["utterances"], lambda r: r["command_seq"] == first["seq"])[0]
    assert said["text"] and all(r["utterance"] == "" for r in rows(out["commands"]))
    # the periodic cadence: about one command per second with nothing said
    time.sleep(4.2)
    periodic = [r for r in rows(out["commands"]) if r["trigger"] == PERIODIC]
    gaps = [(b["t"] - a["t"]) / 1e9 for a, b in zip(periodic, periodic[1:])]
    assert len(periodic) >= 3 and all(0.8 < g < 1.5 for g in gaps), gaps
    periodic_seqs = {r["seq"] for r in periodic}  # and a periodic rerun never speaks: answers come once
    assert not any(u["command_seq"] in periodic_seqs for u in rows(out["utterances"]))
    # an interjection: a new command at once, not at the next tick
    assert run_hirobot("say", "--expect", "2", "leave the bowl where it is").returncode == 0
    heard = wait_rows(out["heard"], lambda r: True)[0]
    replan = wait_rows(out["commands"], lambda r: r["trigger"] == INTERJECTION)[0]
    assert replan["user_text"] == "leave the bowl where it is"
    assert (replan["t"] - heard["t"]) / 1e9 < 0.5, (replan["t"] - heard["t"]) / 1e9
    assert high.popen.poll() is None


def test_unusable_or_unintelligible_words_get_a_clarification_and_the_node_lives_on(spawn, tmp_path):
    high, out = start_graph(spawn, tmp_path)
    assert run_hirobot("prompt", "--expect", "1", "please clear this whole table").returncode == 0
    wait_rows(out["commands"], lambda r: r["trigger"] == PROMPT)
    # empty, 1 MB and not UTF-8: refused before the model, answered with a clarification
    assert spawn(peer("publish-raw", "--topic", "/hirobot/interjection", "--subscribers", "2", "--",
                      "", "repeat:1000000:a", "ff00fe")).wait(30) == 0
    clarifications = wait_rows(out["utterances"], lambda r: r["text"] == CLARIFY)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(clarifications) < 3:
        clarifications = [r for r in rows(out["utterances"]) if r["text"] == CLARIFY]
        time.sleep(0.1)
    assert len(clarifications) >= 3, rows(out["utterances"])
    # gibberish and another language reach the model, which asks again instead of acting on them
    for words in ("blorp zzkx qwv", "¿dónde está la biblioteca?"):
        before = len(rows(out["utterances"]))
        assert run_hirobot("say", "--expect", "2", words).returncode == 0
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(rows(out["utterances"])) <= before:
            time.sleep(0.05)
        assert rows(out["utterances"])[before:][:1] and \
            rows(out["utterances"])[before]["text"].startswith(CLARIFY.split(".")[0]), rows(out["utterances"])[before:]
    # a joint state with NaN positions (a broken driver beside the bridge's good ones) is left out
    spawn(peer("joint-state", "--positions", ",".join(["nan"] * 7), "--seconds", "4"), "nan_state")
    high.wait_for("ignored a joint state with NaN", timeout=15)
    assert high.popen.poll() is None
    time.sleep(1.5)
    assert rows(out["commands"])[-1]["trigger"] == PERIODIC  # still deciding every second

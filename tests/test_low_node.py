"""The low-level node in its own process, fed by the real robot bridge's cameras and joint states."""

from __future__ import annotations

import json
import time

import numpy as np

from conftest import peer
from hirobot_bringup.launcher import executable_path
from hirobot_low.checkpoint import save_checkpoint
from hirobot_low.configuration_flow_vla import FlowVLAConfig
from hirobot_low.modeling_flow_vla import FlowVLA
from test_low_training import TINY

BRIDGE = [executable_path("hirobot_sim", "robot_bridge"), "--ros-args", "-p", "domain:=table_bussing"]


def rows(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def chunks_for_a_pick(spawn, low, out, count: int, timeout: float) -> list:
    """Listen to the chunks, command a pick, and return the first ``count`` or more chunks published."""
    spawn(peer("listen", "--topic", "/hirobot/action_chunk", "--type", "hirobot_msgs/msg/ActionChunk",
               "--out", out), "listener").wait_for("READY")
    assert spawn(peer("command", "--skill", "pick up the red plastic cup")).wait(30) == 0
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and len(rows(out)) < count:
        time.sleep(0.1)
    got = rows(out)
    assert len(got) >= count, low.text()
    return got


def test_node_publishes_chunks_for_real_images_and_switches_command(spawn, tmp_path):
    ckpt = save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt")
    spawn(BRIDGE, "bridge").wait_for("episode: table_bussing")
    low = spawn([executable_path("hirobot_low", "low_level"), "--ros-args", "-p", f"checkpoint:={ckpt}"], "low")
    low.wait_for("low level ready")
    out = tmp_path / "chunks.jsonl"
    got = chunks_for_a_pick(spawn, low, out, 5, timeout=20)
    assert all(r["horizon"] == 10 and r["action_dim"] == 7 and r["size"] == 70 and r["finite"] for r in got)
    assert {r["command"] for r in got} == {"pick up the red plastic cup"}
    assert spawn(peer("command", "--skill", "go back to home position", "--seq", "2")).wait(30) == 0
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and rows(out)[-1]["command"] != "go back to home position":
        time.sleep(0.05)
    assert rows(out)[-1]["command"] == "go back to home position"


def test_node_continues_the_chunk_under_way(spawn, tmp_path):
    """Under one command each chunk starts from the rows of the last one not yet played (counted from
    the joint-state stamps), so it lies nearer them than a fresh chunk does (guide_time 0)."""
    ckpt = save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt")
    spawn(BRIDGE, "bridge").wait_for("episode: table_bussing")
    gaps = {}
    for guide_time in (0.5, 0.0):
        low = spawn([executable_path("hirobot_low", "low_level"), "--ros-args", "-p", f"checkpoint:={ckpt}",
                     "-p", f"guide_time:={guide_time}"], f"low{guide_time}")
        low.wait_for("low level ready")
        got = chunks_for_a_pick(spawn, low, tmp_path / f"chunks{guide_time}.jsonl", 12, timeout=30)
        pair_gaps = []
        for a, b in zip(got, got[1:]):
            shift = round((b["stamp"] - a["stamp"]) / 0.02)
            if not 0 < shift < 8:
                continue
            prev = np.asarray(a["data"]).reshape(10, 7)[shift:]
            pair_gaps.append(np.abs(np.asarray(b["data"]).reshape(10, 7)[:len(prev)] - prev).mean())
        assert len(pair_gaps) >= 5, [r["stamp"] for r in got]
        gaps[guide_time] = float(np.mean(pair_gaps))
        assert low.stop() == 0, low.text()  # the next node must be the only publisher
    assert gaps[0.5] < 0.75 * gaps[0.0], gaps


def test_node_refuses_a_missing_checkpoint(tmp_path):
    import subprocess

    result = subprocess.run([str(executable_path("hirobot_low", "low_level")), "--ros-args", "-p",
                             f"checkpoint:={tmp_path / 'nope'}"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "no low-level checkpoint at" in result.stdout + result.stderr


def test_node_survives_without_cameras_and_with_bad_states(spawn, tmp_path):
    ckpt = save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt")
    low = spawn([executable_path("hirobot_low", "low_level"), "--ros-args", "-p", f"checkpoint:={ckpt}"], "low")
    low.wait_for("low level ready")
    assert spawn(peer("command", "--skill", "pick up the cup")).wait(30) == 0
    low.wait_for("no joint state on /hirobot/joint_states yet: no chunk", timeout=20)
    spawn(peer("joint-state", "--positions", ",".join(["0"] * 7), "--seconds", "20"))
    low.wait_for("no recent image from shoulder, wrist: no chunk", timeout=20)
    assert low.popen.poll() is None


def test_runner_refuses_nan_and_short_states(tmp_path):
    import pytest

    from hirobot_low.policy import LowLevelRunner

    ckpt = save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt")
    runner = LowLevelRunner(str(ckpt))
    images = {c: np.zeros((224, 224, 3), np.uint8) for c in ("shoulder", "wrist")}
    actions, _ = runner.chunk(images, np.zeros(7), "pick up the cup")
    assert actions.shape == (10, 7)
    with pytest.raises(ValueError, match="NaN"):
        runner.chunk(images, np.array([0, 0, np.nan, 0, 0, 0, 0]), "pick up the cup")
    with pytest.raises(ValueError, match="has 3 values"):
        runner.chunk(images, np.zeros(3), "pick up the cup")
    with pytest.raises(KeyError, match="wrist"):
        runner.chunk({"shoulder": images["shoulder"]}, np.zeros(7), "pick up the cup")
    odd = {c: np.zeros((120, 160, 3), np.uint8) for c in ("shoulder", "wrist")}  # another camera size: resized
    assert runner.chunk(odd, np.zeros(7), "pick up the cup")[0].shape == (10, 7)


def test_what_a_runner_does_beside_its_policy_reads_back_from_a_results_row():
    """Results rows record ``execution``'s fields only where used; read back, a row is the dict the
    runner reports, so a resumed run compares like with like (closed_loop refuses a mismatch)."""
    from hirobot_low.policy import execution, recorded_execution

    arm, mobile = {"ready_state": [0.0] * 7}, {"ready_state": [0.0] * 17}
    for meta, options in ((arm, {}), (arm, {"pick_retry_s": 0.0}), (mobile, {}), (mobile, {"base_hold": False}),
                          (mobile, {"ready_pose": False}), ({}, {})):
        done = execution(meta, **options)
        assert recorded_execution({"domain": "any", **done}) == done, (meta, options)
    assert recorded_execution({}) == execution({}) == {"ready_pose": False, "pick_retry_s": 0.0}


def test_runner_continues_the_chunk_under_way_only_for_the_same_command():
    """The shipped policy on a real scene: a chunk made after 5 executed rows, under the same command,
    is guided by the rest of the last one; a new command, or no count of executed rows, starts fresh
    (the same noise then gives exactly the unguided chunk)."""
    import torch

    from hirobot_low.policy import LowLevelRunner
    from hirobot_sim.world import World

    runner = LowLevelRunner("checkpoints/low_table_bussing")
    fresh = LowLevelRunner("checkpoints/low_table_bussing", guide_time=0.0)
    world = World("table_bussing", 1000)
    images, state = world.images(runner.cfg.cameras), world.state()
    world.close()
    pick = f"pick up the {world.layout.objects[0].color} {world.layout.objects[0].kind}"
    gen = torch.Generator().manual_seed(0)
    noises = [torch.randn(1, runner.cfg.horizon, runner.cfg.max_action_dim, generator=gen) for _ in range(6)]
    guided_gap, fresh_gap = [], []
    for noise in noises:
        first, _ = runner.chunk(images, state, pick)
        rest = np.concatenate([first[5:], np.repeat(first[-1:], 5, axis=0)])
        guided, _ = runner.chunk(images, state, pick, noise=noise, executed=5)
        unguided, _ = fresh.chunk(images, state, pick, noise=noise, executed=5)
        guided_gap.append(np.abs(guided - rest).mean())
        fresh_gap.append(np.abs(unguided - rest).mean())
    assert np.mean(guided_gap) < 0.5 * np.mean(fresh_gap), (guided_gap, fresh_gap)
    # another command, or no executed count: the fresh chunk, bit for bit
    other = "put the napkin in the trash bin"
    for command, executed in ((other, 5), (pick, None)):
        runner.chunk(images, state, pick)
        a, _ = runner.chunk(images, state, command, noise=noises[0], executed=executed)
        b, _ = fresh.chunk(images, state, command, noise=noises[0])
        assert np.array_equal(a, b)
    # a drive stays fresh under its own command too (policy.FRESH_COMMANDS)
    drive = "go to the table"
    runner.chunk(images, state, drive)
    a, _ = runner.chunk(images, state, drive, noise=noises[0], executed=5)
    assert np.array_equal(a, fresh.chunk(images, state, drive, noise=noises[0])[0])


def test_a_mobile_base_stands_still_in_arm_skills_and_drives_as_the_policy_says():
    """Grocery's shipped policy at the shelf stop: under pick, put and home commands the chunk's base
    velocities are exactly 0 (policy.BASE_HOLD_COMMANDS), its arm rows are the policy's own (the same
    noise gives them bit for bit without the hold); a drive keeps the policy's base velocities. Off, the
    pick's base rows are the flow's, not 0. The results record the hold for a mobile base only."""
    import torch

    from hirobot_low.policy import LowLevelRunner, execution
    from hirobot_sim.expert import SHELF_STOP, pick_label
    from hirobot_sim.world import World

    held, free = (LowLevelRunner("checkpoints/low_grocery", ready_pose=False, base_hold=b) for b in (True, False))
    world = World("grocery", 1000)
    world.set_base_pose(*SHELF_STOP)
    images, state = world.images(held.cfg.cameras), world.state()
    world.close()
    noise = torch.randn(1, held.cfg.horizon, held.cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
    base = slice(14, 16)
    for command in (pick_label(world.layout, world.layout.objects[0].id), "put the soda in the basket",
                    "go back to home position", "go to the table"):
        a, _ = held.chunk(images, state, command, noise=noise)
        b, _ = free.chunk(images, state, command, noise=noise)
        assert np.array_equal(a[:, :14], b[:, :14]), command
        if command.startswith("go to "):
            assert np.array_equal(a, b) and np.abs(a[:, base]).max() > 0.1
        else:
            assert not a[:, base].any() and b[:, base].any(), command
    assert held.execution["base_hold"] and "base_hold" not in free.execution
    assert "base_hold" not in LowLevelRunner("checkpoints/low_table_bussing").execution
    assert "base_hold" not in execution({})


def test_runner_starts_picks_from_the_ready_pose():
    """The shipped policy in a real MuJoCo world: at the demos' start pose a pick is the policy's at once;
    from elsewhere the arm first makes the scripted move there (grippers open) and the real arm arrives;
    then the pick is the policy's fresh chunk. Home is that move and stays there; off, nothing is scripted."""
    import torch

    from hirobot_low.policy import HOME_COMMAND, LowLevelRunner, READY_TOLERANCE
    from hirobot_sim.world import World

    runner = LowLevelRunner("checkpoints/low_table_bussing")
    plain = LowLevelRunner("checkpoints/low_table_bussing", ready_pose=False)
    ready, joints = runner.ready, list(range(6))
    world = World("table_bussing", 1000)
    obj = world.layout.objects[0]
    pick = f"pick up the {obj.color} {obj.kind}"
    noise = torch.randn(1, runner.cfg.horizon, runner.cfg.max_action_dim, generator=torch.Generator().manual_seed(0))

    def policy_chunk(r):
        return r.chunk(world.images(r.cfg.cameras), world.state(), pick, noise=noise)[0]

    assert np.abs(world.state()[joints] - ready[joints]).max() < READY_TOLERANCE  # episodes start there
    assert np.array_equal(policy_chunk(runner), policy_chunk(plain))
    away = ready[joints] + np.array([0.4, 0.3, -0.3, 0.2, 0.1, -2.5], dtype=np.float32)
    world.set_arm_configuration(0, away)
    world.settle(0.2)
    start = world.state()
    moves, executed = 0, None
    while True:
        a, _ = runner.chunk(world.images(runner.cfg.cameras), world.state(), pick, noise=noise, executed=executed)
        if moves and np.array_equal(a, policy_chunk(plain)):
            break  # arrived: the policy's fresh chunk
        assert moves < 20, "the scripted move never ended"
        if not moves:  # from where the arm is, straight to the ready pose, the grippers open
            gap = np.abs(a[:, joints] - ready[joints])
            assert np.all(np.diff(gap, axis=0) <= 1e-6) and np.abs(a[0, joints] - start[joints]).max() < 0.05
            assert np.all(a[:, 6] == 0.0)
        for row in a[:5]:
            world.step(row)
        moves, executed = moves + 1, 5
    assert np.abs(world.state()[joints] - ready[joints]).max() < READY_TOLERANCE, world.state()
    assert 10 <= moves <= 14  # 1 s of move and 0.2 s still, a chunk every 0.1 s
    # home is the same move, then holds the pose (the policy never acts under it)
    world.set_arm_configuration(0, away)
    held = [runner.chunk(world.images(runner.cfg.cameras), world.state(), HOME_COMMAND, executed=e)[0]
            for e in (None, *[5] * 15)]
    assert np.allclose(held[-1][:, joints], ready[joints]) and np.allclose(held[-1], held[-2])
    # off: from there too the pick is the policy's
    world.set_arm_configuration(0, away)
    scripted = runner.chunk(world.images(runner.cfg.cameras), world.state(), pick, noise=noise)[0]
    assert not np.allclose(policy_chunk(plain), scripted, atol=0.05)
    world.close()


def test_runner_starts_a_drive_from_the_ready_pose_and_never_starts_it_over():
    """The shipped grocery policy in a real MuJoCo world at the shelf: "go to the table" with an arm away
    from the ready pose (a missed pick's) first moves the arms there with the base still, then the
    policy drives; a drive acted on past pick_retry_s is not started over as a pick would be."""
    import torch

    from hirobot_low.policy import LowLevelRunner, READY_TOLERANCE
    from hirobot_sim.expert import SHELF_STOP
    from hirobot_sim.world import World

    runner = LowLevelRunner("checkpoints/low_grocery", pick_retry_s=1.0)
    plain = LowLevelRunner("checkpoints/low_grocery", ready_pose=False)
    assert runner.execution["ready_before_drives"] and "ready_before_drives" not in plain.execution
    joints, base = runner._joint_dims(), slice(14, 16)
    world = World("grocery", 1000)
    world.set_base_pose(*SHELF_STOP)
    world.settle(0.2)
    noise = torch.randn(1, runner.cfg.horizon, runner.cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
    drive = "go to the table"

    def chunk(r, executed=None):
        return r.chunk(world.images(r.cfg.cameras), world.state(), drive, noise=noise, executed=executed)[0]

    assert np.array_equal(chunk(runner), chunk(plain))  # at the ready pose the drive is the policy's at once
    world.set_arm_configuration(1, runner.ready[7:13] + np.array([0.5, 0.4, -0.4, 0.3, 0.2, 0.5], dtype=np.float32))
    world.settle(0.2)
    moves, executed = 0, None
    while True:
        a = chunk(runner, executed)
        if np.abs(a[:, base]).max() > 0:
            break  # arrived: the policy drives
        assert moves < 20, "the scripted move never ended"
        for row in a[:5]:
            world.step(row)
        moves, executed = moves + 1, 5
    assert 10 <= moves <= 14 and np.abs(world.state()[joints] - runner.ready[joints]).max() < READY_TOLERANCE
    for _ in range(15):  # 1.5 s of driving, past the 1 s a pick is given
        for row in a[:5]:
            world.step(row)
        a = chunk(runner, 5)
        assert np.abs(a[:, base]).max() > 0
    assert runner.retries == 0
    world.close()


def test_runner_retries_a_missed_pick_from_the_ready_pose():
    """The shipped policy in a real MuJoCo world: a pick the policy has acted on for pick_retry_s starts
    over with the scripted move to the ready pose (grippers open); a put never does, and 0 turns it off."""
    from hirobot_low.policy import LowLevelRunner, READY_TOLERANCE
    from hirobot_sim.world import World

    def chunks_until_scripted(runner, world, command, limit, holding=None):
        """Chunks (0.1 s each) the policy acts on before the runner sends a scripted move, or None."""
        ready, joints = runner.ready, list(range(6))
        executed = None
        for k in range(limit):
            a, _ = runner.chunk(world.images(runner.cfg.cameras), world.state(), command, executed=executed,
                                holding=holding)
            gap = np.abs(a[:, joints] - ready[joints]).max(axis=1)
            if k and np.all(a[:, 6] == 0.0) and np.all(np.diff(gap) <= 1e-6) and gap[0] > READY_TOLERANCE:
                return k
            for row in a[:5]:
                world.step(row)
            executed = 5
        return None

    # and a pick whose gripper reports holding something has not missed (the gripper's object detection)
    for retry, command, expected, holding in ((1.0, "pick", 10, None), (1.0, "put", None, None), (0.0, "pick", None, None),
                                              (1.0, "pick", None, True), (1.0, "pick", 10, False)):
        runner = LowLevelRunner("checkpoints/low_table_bussing", pick_retry_s=retry)
        world = World("table_bussing", 1000)
        obj = world.layout.objects[0]
        label = f"pick up the {obj.color} {obj.kind}" if command == "pick" else "put the napkin in the trash bin"
        assert chunks_until_scripted(runner, world, label, 16, holding) == expected, (retry, command, holding)
        assert runner.retries == (expected is not None)  # what the node logs
        world.close()


def test_closed_loop_evaluation_runs_and_scores(tmp_path):
    from hirobot_low.evaluate import run_episode, summarize
    from hirobot_low.policy import LowLevelRunner

    runner = LowLevelRunner(str(save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt")))
    assert runner.ready is None  # a checkpoint without a ready_state: every command is the policy's
    ep = run_episode(runner, "table_bussing", 1000, task="only_trash", time_scale=0.1)
    kinds = [s["kind"] for s in ep["skills"]]
    assert kinds[0] == "pick" and kinds[-1] == "home" and 0.0 <= ep["progress"] <= 1.0
    # an untrained policy does not pick anything up: the scorer must say so
    assert not ep["skills"][0]["success"] and ep["progress"] == 0.0
    assert ep["skills"][1]["kind"] == "place" and ep["skills"][1].get("skipped")  # nothing held, nothing placed
    summary = summarize([ep])
    assert summary["per_skill_kind"]["pick"] == 0.0 and summary["task_progress"] == 0.0
    # retried from home, each missed pick's second attempt waits for the home skill's time (3 s, scaled)
    homed = run_episode(runner, "table_bussing", 1000, task="only_trash", time_scale=0.1, home_between_attempts=True)
    assert [s["label"] for s in homed["skills"]] == [s["label"] for s in ep["skills"]]
    picks = sum(s["kind"] == "pick" for s in ep["skills"])
    assert abs(homed["sim_seconds"] - ep["sim_seconds"] - picks * 0.3) < 0.05, (homed["sim_seconds"], ep["sim_seconds"])


def test_a_pick_is_over_once_its_object_is_held_and_lifted_as_its_demo_segment_ends():
    """The oracle hands over to the next command where a pick's demos end it, after the lift: at the
    grasp's first instant the gripper is half closed on an object still down, where no put's demo
    starts (the grocery basket was let go there and jammed in the table)."""
    from hirobot_low.evaluate import PICK_LIFT_M, skill_done
    from hirobot_sim.expert import Expert, pick_label
    from hirobot_sim.world import World

    world = World("table_bussing", 1000, render=False)
    obj = world.layout.objects[0].id
    step = (pick_label(world.layout, obj), "pick", obj)
    start_z = float(world.position(obj)[2])
    seen = []  # per control step: (held, done by the lift rule, done by the grasp alone)
    expert = Expert(world, on_step=lambda action, label: seen.append(
        (obj in world.held, skill_done(world, step, start_z), skill_done(world, step))))
    assert expert.pick(obj, step[0])
    world.close()
    held, lifted, grasped = (np.array(column) for column in zip(*seen))
    first_held = int(np.argmax(held))
    assert held.any() and np.array_equal(grasped, held)
    assert not lifted[: first_held + 5].any() and lifted[-1]  # done a lift (>= 0.1 s) after the grasp, in the demo


def test_a_drive_is_over_once_its_base_is_settled_at_its_stop_as_its_demo_segment_ends():
    """The oracle hands over where a drive's demos end it, the base settled on its stop: at the first
    instant inside the stop's tolerance the expert's base is still turning, up to 0.1 rad off, and every
    pick at the shelf then started from a heading no pick's demo starts from."""
    from hirobot_low.evaluate import DRIVE_DONE_RAD, skill_done
    from hirobot_sim.expert import SHELF_STOP, STOP_TOLERANCE_RAD, Expert, base_at
    from hirobot_sim.world import World

    world = World("grocery", 1000, render=False)
    world.set_base_pose(0.3, 0.35, 1.2)  # off to one side, facing away: the drive turns as it arrives
    step = ("go to the shelf", "drive", SHELF_STOP)
    seen = []  # per control step: (inside the stop's tolerance, done, the heading's error)
    expert = Expert(world, on_step=lambda action, label: seen.append(
        (base_at(world, SHELF_STOP), skill_done(world, step), abs(world.base_pose()[2] - SHELF_STOP[2]))))
    expert.drive_to(SHELF_STOP[:2], SHELF_STOP[2], step[0])
    world.close()
    inside, done, yaw_error = (np.array(column) for column in zip(*seen))
    first_inside, first_done = int(np.argmax(inside)), int(np.argmax(done))
    assert inside.any() and done[-1] and not done[:first_inside].any()
    assert yaw_error[first_inside] > DRIVE_DONE_RAD and first_done > first_inside  # still turning there
    assert yaw_error[first_done:].max() < DRIVE_DONE_RAD < STOP_TOLERANCE_RAD


def test_the_target_head_reads_at_the_ready_pose_where_each_named_object_lies():
    """The shipped bussing policy's target head, read at the ready pose on held-out layouts, puts most
    pick commands' object nearer it than any other object of the layout (it follows the words, not one
    habitual spot), and the summary's error is the distance to the object named. A mobile base is read
    at the shelf stop, where its item picks start."""
    import pytest
    from hirobot_low.evaluate import head_error_summary, target_head_estimates
    from hirobot_low.policy import LowLevelRunner

    runner = LowLevelRunner("checkpoints/low_table_bussing")
    rows, own_nearest = [], 0
    for seed in (1000, 1001, 1002):
        layout_rows = target_head_estimates(runner, "table_bussing", seed)
        assert len(layout_rows) == len({r["label"] for r in layout_rows}) >= 3  # one row per object here
        for r in layout_rows:
            others = [o for other in layout_rows if other is not r for o in other["objects"]]
            own = np.hypot(*np.subtract(r["estimate"], r["objects"][0]))
            own_nearest += own < min(np.hypot(*np.subtract(r["estimate"], o)) for o in others)
        rows += layout_rows
    assert own_nearest >= 0.75 * len(rows), (own_nearest, len(rows))
    summary = head_error_summary(rows)
    errors = [100 * np.hypot(*np.subtract(r["estimate"], r["objects"][0])) for r in rows]
    assert summary["objects"] == len(rows) and summary["median_cm"] == pytest.approx(float(np.median(errors)))
    # a mobile base is read where its picks start, at the shelf stop, and its head's base-frame estimate
    # is brought into the world: on the shelf's row, 1.24 m out, not half a metre ahead of the origin
    grocery = [r for seed in (1000, 1001) for r in target_head_estimates(LowLevelRunner("checkpoints/low_grocery"), "grocery", seed)]
    assert len(grocery) >= 8 and all(abs(r["estimate"][0] - r["objects"][0][0]) < 0.1 for r in grocery), grocery
    assert head_error_summary(grocery)["median_cm"] < 15.0


def test_the_true_goal_diagnostic_feeds_the_expert_the_point_the_skill_is_about(tmp_path):
    """``evaluate --true-goal``: a pick's point is its item, a put's the basket where the base has carried
    it (its real body, not the layout's base-frame number read as a world point), drives have none. Fed to
    the runner in the head's frame, the head's own estimate gives the very chunk the head would, another
    point another chunk; the run records the protocol."""
    import torch

    from hirobot_low import evaluate
    from hirobot_low.policy import LowLevelRunner
    from hirobot_sim.expert import SHELF_STOP, pick_label
    from hirobot_sim.world import World

    world = World("grocery", 1000)
    world.set_base_pose(*SHELF_STOP)
    world.settle(0.3)
    item = world.layout.objects[0]
    pick = (pick_label(world.layout, item.id), "pick", item.id)
    assert np.allclose(evaluate.true_point(world, pick), world.position(item.id))
    put = ("put the soda in the basket", "place", item.id, "basket")
    assert np.linalg.norm(evaluate.true_point(world, put)[:2] - world.position("basket")[:2]) < 0.03
    assert evaluate.true_point(world, ("go to the table", "drive", "table")) is None
    runner = LowLevelRunner("checkpoints/low_grocery", ready_pose=False)
    images, state = world.images(runner.cfg.cameras), world.state()
    world.close()
    noise = torch.randn(1, runner.cfg.horizon, runner.cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        where = runner.model.encode_prefix(runner.batch(images, state, pick[0]), with_tokens=True)[3][0].numpy() / 10
    own, _ = runner.chunk(images, state, pick[0], noise=noise)
    fed, _ = runner.chunk(images, state, pick[0], noise=noise, goal=where)
    moved, _ = runner.chunk(images, state, pick[0], noise=noise, goal=where + [0.0, 0.2, 0.0])
    assert np.allclose(own, fed, atol=1e-5) and not np.allclose(own, moved, atol=1e-3)

    ckpt = str(save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt"))
    out = tmp_path / "eval.json"
    assert evaluate.main(["--domain", "table_bussing", "--checkpoint", ckpt, "--time-scale", "0.05", "--episodes", "1",
                          "--true-goal", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["run"]["true_goal"] is True


def test_evaluation_runs_in_workers_and_resumes(tmp_path, capsys):
    """``--workers`` gives the episodes one process each and the same results as one process; an
    interrupted ``--out`` resumes with the seeds it lacks; another run's or a broken file is refused
    and left as it was."""
    from hirobot_low import evaluate

    ckpt = str(save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt"))
    common = ["--domain", "table_bussing", "--checkpoint", ckpt, "--time-scale", "0.05"]
    out = tmp_path / "eval.json"
    assert evaluate.main(common + ["--episodes", "2", "--workers", "2", "--out", str(out)]) == 0
    first = json.loads(out.read_text())
    assert [ep["seed"] for ep in first["episodes"]] == [1000, 1001]
    assert evaluate.main(common + ["--episodes", "3", "--out", str(out)]) == 0
    assert "2 episodes there, 1 to run" in capsys.readouterr().err
    resumed = json.loads(out.read_text())
    assert [ep["seed"] for ep in resumed["episodes"]] == [1000, 1001, 1002]
    assert resumed["episodes"][:2] == first["episodes"]  # kept, not run again
    alone = tmp_path / "alone.json"  # one process, the same seeds: the same episodes
    assert evaluate.main(common + ["--episodes", "3", "--workers", "1", "--out", str(alone)]) == 0
    assert json.loads(alone.read_text())["episodes"] == resumed["episodes"]
    assert resumed["summary"]["per_skill"] == evaluate.summarize(resumed["episodes"])["per_skill"]

    other = str(save_checkpoint(FlowVLA(FlowVLAConfig(**TINY)), tmp_path / "ckpt"))  # new weights, same path
    before = out.read_bytes()
    assert evaluate.main(common[:3] + [other] + common[4:] + ["--episodes", "3", "--out", str(out)]) == 2
    assert "holds another run" in capsys.readouterr().err and out.read_bytes() == before
    broken = tmp_path / "broken.json"
    broken.write_text('{"episodes": [')
    assert evaluate.main(common + ["--out", str(broken)]) == 2
    assert "is not a low-level evaluation result" in capsys.readouterr().err
    assert broken.read_text() == '{"episodes": ['


def test_a_grocery_evaluation_records_the_drive_limit_the_base_hold_and_the_drives_start(tmp_path, capsys):
    """A domain with drives records the drive's time limit and where it ends, the base hold and the drives'
    start from the ready pose with its results, so a file run under the old 8 s limit, with drives ended
    at the stop's tolerance, without the hold, or with drives started wherever the arm was, is not
    resumed into a new run's numbers."""
    from hirobot_low import evaluate

    out = tmp_path / "eval.json"
    common = ["--domain", "grocery", "--checkpoint", "checkpoints/low_grocery", "--time-scale", "0.02", "--episodes", "1"]
    assert evaluate.main(common + ["--out", str(out)]) == 0
    done = json.loads(out.read_text())
    assert done["run"]["drive_limit_s"] == evaluate.TIME_LIMIT["drive"] and done["run"]["base_hold"] is True
    assert done["run"]["ready_before_drives"] is True
    assert done["run"]["drive_done"] == [evaluate.DRIVE_DONE_M, evaluate.DRIVE_DONE_RAD]
    for field in ("drive_limit_s", "drive_done", "ready_before_drives"):
        older = dict(done, run={k: v for k, v in done["run"].items() if k != field})
        out.write_text(json.dumps(older))
        assert evaluate.main(common + ["--out", str(out)]) == 2
        assert "holds another run" in capsys.readouterr().err
    assert evaluate.main(common + ["--no-base-hold", "--out", str(tmp_path / "free.json")]) == 0
    assert "base_hold" not in json.loads((tmp_path / "free.json").read_text())["run"]

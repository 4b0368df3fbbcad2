"""The MuJoCo world without ROS: scenes, seeds, the scorer, the expert, episodes, chunk execution."""

from __future__ import annotations

import numpy as np
import pytest

from hirobot_sim.execution import ChunkExecutor, ChunkRejected, validate_chunk
from hirobot_sim.scene import DOMAINS, FIXED_CAMERAS, project_to_camera, sample_layout, state_layout
from hirobot_sim.tasks import TaskSpec, make_task, score, score_world, tasks_for
from hirobot_sim.world import ACTION_DIM, World


@pytest.mark.parametrize("domain", DOMAINS)
def test_scene_loads_and_renders_every_camera(domain):
    world = World(domain, seed=0)
    try:
        assert len(world.layout.cameras) == 3
        for cam, img in world.images().items():
            assert img.shape == (224, 224, 3) and img.dtype == np.uint8
            assert img.std() > 10, f"{cam} image is flat"
        assert world.state().shape == ({"table_bussing": 7, "sandwich": 14, "grocery": 17}[domain],)
        assert state_layout(len(world.state())) == (len(world.arms), domain == "grocery")
        lo, hi = world.action_limits()
        assert lo.shape == hi.shape == (ACTION_DIM[domain],)
    finally:
        world.close()


@pytest.mark.parametrize("domain", DOMAINS)
def test_seeds_reproduce_layouts(domain):
    a, b, c = sample_layout(domain, 7), sample_layout(domain, 7), sample_layout(domain, 8)
    assert [(o.kind, o.color, o.pos) for o in a.objects] == [(o.kind, o.color, o.pos) for o in b.objects]
    assert [(o.kind, o.color, o.pos) for o in a.objects] != [(o.kind, o.color, o.pos) for o in c.objects]
    w1, w2 = World(domain, 7, render=False), World(domain, 7, render=False)
    assert np.array_equal(w1.data.qpos, w2.data.qpos)


@pytest.mark.parametrize("domain", ["table_bussing", "sandwich"])
def test_fixed_camera_projection_lands_on_the_rendered_object(domain):
    """project_to_camera is what the low level's keypoint loss is trained on: it must hit the object
    that MuJoCo draws at that pixel (segmentation rendering, so color does not matter)."""
    import mujoco

    world = World(domain, seed=4)
    try:
        renderer = mujoco.Renderer(world.model, 224, 224)
        renderer.enable_segmentation_rendering()
        for cam in FIXED_CAMERAS[domain]:
            renderer.update_scene(world.data, cam.name)
            seg = renderer.render()[..., 0]                       # geom id per pixel
            hits = 0
            for o in world.layout.objects:
                x, y = project_to_camera(cam, world.position(o.id))
                col, row = int((x + 1) / 2 * 224), int((y + 1) / 2 * 224)
                body = world.model.geom_bodyid[seg[row, col]] if seg[row, col] >= 0 else -1
                hits += body == world.body[o.id]
            # the shoulder camera looks past the arm, which may hide an object or two
            assert hits >= len(world.layout.objects) - (2 if cam.name == "shoulder" else 0), cam.name
        renderer.close()
    finally:
        world.close()


def test_unknown_domain_and_task_are_clear_errors():
    with pytest.raises(ValueError, match="per arm"):
        state_layout(9)
    with pytest.raises(ValueError, match="unknown domain 'kitchen'"):
        sample_layout("kitchen", 0)
    with pytest.raises(ValueError, match="unknown table bussing task"):
        make_task(sample_layout("table_bussing", 0), "juggle")


# --- scorer on constructed states ------------------------------------------------------------------
SPEC = TaskSpec("table_bussing", "only_trash", "clean up only the trash",
                targets={"cup": "trash_bin", "wrapper": "trash_bin"}, forbidden=["plate"])
START = {"cup": (0.4, 0, 0), "wrapper": (0.5, 0.1, 0), "plate": (0.4, -0.2, 0)}


def test_scorer_counts_objects_in_place():
    where = {"cup": "trash_bin"}
    s = score(SPEC, START, START, lambda o, c: where.get(o) == c)
    assert s.progress == 0.5 and s.placed == ["cup"] and s.violations == [] and not s.success
    where["wrapper"] = "trash_bin"
    assert score(SPEC, START, START, lambda o, c: where.get(o) == c).success


def test_scorer_flags_moved_or_binned_forbidden_objects():
    moved = dict(START, plate=(0.45, -0.2, 0))
    inside = {"cup": "trash_bin", "wrapper": "trash_bin"}
    s = score(SPEC, moved, START, lambda o, c: inside.get(o) == c)
    assert s.progress == 1.0 and s.violations == ["plate"] and not s.success
    nudged = dict(START, plate=(0.41, -0.2, 0))  # 1 cm: within tolerance
    assert score(SPEC, nudged, START, lambda o, c: inside.get(o) == c).violations == []
    binned = dict(inside, plate="trash_bin")
    assert score(SPEC, START, START, lambda o, c: binned.get(o) == c).violations == ["plate"]


def test_task_library_semantics():
    lay = sample_layout("table_bussing", 1)
    spec = make_task(lay, "only_trash")
    assert all(lay.object(o).kind_info.category == "trash" and d == "trash_bin" for o, d in spec.targets.items())
    assert all(lay.object(o).kind_info.category != "trash" for o in spec.forbidden)
    sandwich = sample_layout("sandwich", 2)
    veg = make_task(sandwich, "vegetarian")
    assert not any("meat" in sandwich.object(o).kind_info.attributes for o in veg.targets)
    first, *_, last = veg.targets
    assert sandwich.object(first).kind == sandwich.object(last).kind == "bread"


@pytest.mark.parametrize("domain", DOMAINS)
def test_expert_completes_a_task(domain):
    from hirobot_sim.expert import run_task

    world = World(domain, 5, render=False)
    spec = make_task(world.layout, tasks_for(world.layout)[0])
    expert = run_task(world, spec, rng=np.random.default_rng(5))
    result = score_world(spec, world)
    assert result.success, (spec.to_dict(), result)
    labels = [s.label for s in expert.segments]
    assert labels[-1] == "go back to home position" and any(lab.startswith("pick up") for lab in labels)
    durations = [(s.end - s.start) / 50 for s in expert.segments]
    assert all(0.3 <= d <= 8.0 for d in durations), durations


def test_shuffled_order_keeps_pairs_and_bread_in_place():
    from hirobot_sim.expert import plan, shuffled_plan as shuffled

    layout = sample_layout("sandwich", 1000)
    steps = plan(layout, make_task(layout, "everything"))
    orders = {tuple(s[0] for s in shuffled(steps, np.random.default_rng(seed))) for seed in range(20)}
    assert len(orders) > 1  # the fillings do move
    for order in orders:
        assert sorted(order) == sorted(s[0] for s in steps)
        assert order[0] == "pick up one slice of bread" and order[-3] == "pick up one slice of bread"
        assert order[-1] == "go back to home position"
        for i, label in enumerate(order):  # each put right after its pick
            if label.startswith("put"):
                assert order[i - 1].startswith("pick up")
    bussing = sample_layout("table_bussing", 1001)
    steps = plan(bussing, make_task(bussing, "bus_all"))
    picks = [s[2] for s in shuffled(steps, np.random.default_rng(3)) if s[1] == "pick"]
    assert sorted(picks) == sorted(s[2] for s in steps if s[1] == "pick")
    assert picks != [s[2] for s in steps if s[1] == "pick"]


def test_expert_takes_the_objects_in_a_random_order_when_asked():
    """Demos in the plan's order always take the farthest object first; shuffled ones fill in the
    states a high level that asks for another object leads to."""
    from hirobot_sim.expert import plan, run_task

    world = World("table_bussing", 1001, render=False)
    spec = make_task(world.layout, "bus_all")
    expert = run_task(world, spec, rng=np.random.default_rng(1), order_rng=np.random.default_rng(3))
    assert score_world(spec, world).success
    picks = [s.label for s in expert.segments if s.label.startswith("pick up")]
    planned = [s[0] for s in plan(world.layout, spec) if s[1] == "pick"]
    assert sorted(dict.fromkeys(picks)) == sorted(planned) and list(dict.fromkeys(picks)) != planned



def test_expert_starts_every_pick_from_the_start_pose_when_asked():
    """Demos where only the first pick starts from the start pose teach a two-armed policy that the start
    pose means the left slice of bread; the runner starts every pick there (hirobot_low.policy)."""
    from hirobot_sim.expert import run_task
    from hirobot_sim.scene import READY_TOLERANCE, arm_joint_dims

    world = World("sandwich", 3, render=False)
    spec = make_task(world.layout, "no:cheese")
    start = world.state()
    states = []
    expert = run_task(world, spec, rng=np.random.default_rng(3), on_step=lambda a, label: states.append(world.state()),
                      ready_before_picks=True)
    assert score_world(spec, world).success
    joints = [d for arm in range(2) for d in arm_joint_dims(arm)]
    picks = [s for s in expert.segments if s.label.startswith("pick up")]
    assert len(picks) >= 4
    for seg in picks:  # the state a pick's first action is chosen from
        assert np.abs(states[seg.start][joints] - start[joints]).max() < READY_TOLERANCE, seg
    labels = [s.label for s in expert.segments]
    for i, label in enumerate(labels[1:], 1):
        if label.startswith("pick up"):
            assert labels[i - 1] == "go back to home position", labels
    plain = run_task(World("sandwich", 3, render=False), spec, rng=np.random.default_rng(3))
    assert "go back to home position" not in [s.label for s in plain.segments][:-1]  # off: as before


def test_expert_starts_every_drive_from_the_start_pose_when_asked():
    """The drive back to the table otherwise starts wherever the last put left the arm, and the runner
    starts a drive from the start pose (hirobot_low.policy.READY_COMMANDS)."""
    from hirobot_sim.expert import run_task
    from hirobot_sim.scene import READY_TOLERANCE, arm_joint_dims

    def record(**flags):
        world = World("grocery", 5, render=False)
        spec = make_task(world.layout, tasks_for(world.layout)[0])
        states = []
        expert = run_task(world, spec, rng=np.random.default_rng(5), ready_before_picks=True,
                          on_step=lambda a, label: states.append(world.state()), **flags)
        assert score_world(spec, world).success, flags
        return states, expert.segments

    joints = [d for arm in range(2) for d in arm_joint_dims(arm)]
    start = World("grocery", 5, render=False).state()
    for ready in (True, False):
        states, segments = record(ready_before_drives=ready)
        drives = [i for i, seg in enumerate(segments) if seg.label.startswith("go to ")]
        assert [segments[i].label for i in drives] == ["go to the shelf", "go to the table"]
        back = segments[drives[1]]
        assert (segments[drives[1] - 1].label == "go back to home position") == ready
        at_ready = np.abs(states[back.start][joints] - start[joints]).max() < READY_TOLERANCE
        assert at_ready == ready, "without the flag the drive back starts where the last put left the arm"


def test_expert_drives_with_noise_and_records_the_way_back():
    """The grocery policy turns past the table's heading and never comes back: no demo shows it. With
    drive noise (DART) the base overshoots and the expert's recorded commands bring it back; the noise
    itself is executed, not recorded."""
    from hirobot_sim.expert import run_task

    def drive(noise):
        world = World("grocery", 5, render=False)
        spec = make_task(world.layout, tasks_for(world.layout)[0])
        rows = []
        run_task(world, spec, rng=np.random.default_rng(5), ready_before_picks=True, drive_noise=noise,
                 noise_rng=np.random.default_rng([5, 2]),
                 on_step=lambda a, label: rows.append((world.base_pose()[2], a[-1], label)))
        assert score_world(spec, world).success, noise
        return rows

    clean, noisy = drive(0.0), drive(0.5)
    assert min(yaw for yaw, *_ in clean) > -np.pi - 0.01  # the clean half turn stops at the table's heading
    to_table = [yaw for yaw, _, label in noisy if label == "go to the table"]
    assert max(to_table) < 0.5, "the noisy half turn went the other way round"  # the demos must agree on it
    assert min(to_table) < -np.pi - 0.2, "no overshoot to learn from"
    assert max(abs(turn) for _, turn, _ in noisy) <= 1.5  # the expert's own limit: the noise was not recorded
    assert [r[1:] for r in drive(0.5)] == [r[1:] for r in noisy]  # seeded


def test_expert_never_does_a_demo_with_the_wrist_rolled_over(monkeypatch):
    """Table bussing seed 369: solved from home, the first hover put the wrist roll at its -3.1 limit
    and the whole demo was done that way (its actions hundreds of the roll's standard deviations off
    every other demo's, the spikes in a training run's loss). The roll stays near 0, the demo succeeds."""
    from hirobot_sim import expert as E

    world = World("table_bussing", 369, render=False)
    spec = make_task(world.layout, "color:reddish")
    solved = []
    solve = E.solve_ik

    def spy(*args, **kwargs):
        solved.append(solve(*args, **kwargs))
        return solved[-1]

    monkeypatch.setattr(E, "solve_ik", spy)
    E.run_task(world, spec, rng=np.random.default_rng(369))
    assert score_world(spec, world).success
    assert solved and max(abs(q[E.WRIST_ROLL]) for q in solved) < 0.5
    assert abs(world.state()[E.WRIST_ROLL]) < 0.5


def test_episode_round_trip_and_cache(tmp_path):
    from hirobot_sim.episodes import DemoDataset, load_episode, record_episode

    summary = record_episode("table_bussing", 3, tmp_path)
    assert summary["success"]
    ep = load_episode(tmp_path / "table_bussing_00003")
    assert ep.action.shape == (summary["steps"], 7) and ep.state.shape == (summary["steps"], 7)
    assert set(ep.images) == {"shoulder", "wrist", "front"} and ep.images["wrist"].shape[1:] == (224, 224, 3)
    assert len(ep.image_steps) == -(-summary["steps"] // 5)
    # segments tile the episode and carry the labels each step was recorded with
    assert ep.segments[0]["start"] == 0 and ep.segments[-1]["end"] == ep.num_steps
    for a, b in zip(ep.segments, ep.segments[1:]):
        assert a["end"] == b["start"]
    for seg in ep.segments:
        assert set(ep.labels[seg["start"]:seg["end"]]) == {seg["label"]}
    ds = DemoDataset(tmp_path)
    first, again = ds.episode(0), ds.episode(0)
    cached = list(ds.cache_dir.glob("*.npz"))
    assert cached and np.array_equal(first.action, again.action)
    assert cached[0].stat().st_size < sum(v.nbytes for v in ep.images.values()) / 4  # compressed
    assert np.array_equal(first.images["wrist"], ep.images["wrist"]) and again.labels == ep.labels
    # a truncated episode is refused, not half-loaded
    mcap = next((tmp_path / "table_bussing_00003").glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated"):
        load_episode(tmp_path / "table_bussing_00003")


# --- chunk execution ---------------------------------------------------------------------------
LOW, HIGH = np.full(2, -1.0, np.float32), np.full(2, 1.0, np.float32)


def chunk(values):
    return np.asarray(values, np.float32).reshape(-1, 2)


def test_executor_plays_rows_on_time_and_holds_after_timeout():
    ex = ChunkExecutor(timeout=0.1)
    assert ex.submit(chunk([[0, 0], [1, 0], [2, 0]]) / 4, stamp=10.0, period=0.02, now=10.0) == 0
    assert ex.action_at(10.0)[0][0] == 0 and ex.action_at(10.021)[0][0] == 0.25 and ex.action_at(10.045)[0][0] == 0.5
    assert ex.action_at(10.1)[1] == "last row"
    assert ex.action_at(10.2) == (None, "hold")


def test_newer_chunk_takes_over_at_the_current_index_and_skips_the_past():
    ex = ChunkExecutor(timeout=0.5)
    ex.submit(chunk(np.zeros((10, 2))), stamp=0.0, period=0.02, now=0.0)
    ex.action_at(0.0)
    newer = chunk(np.arange(20).repeat(2) / 100)
    start = ex.submit(newer, stamp=0.05, period=0.02, now=0.091)  # arrives 41 ms after its stamp
    assert start == 2  # rows 0 and 1 were due before it arrived: skipped, not replayed
    assert ex.action_at(0.091)[0][0] == pytest.approx(0.02)
    assert ex.action_at(0.111)[0][0] == pytest.approx(0.03)
    with pytest.raises(ChunkRejected, match="stamped"):
        ex.submit(newer, stamp=0.01, period=0.02, now=0.12)
    with pytest.raises(ChunkRejected, match="stale"):
        ex.submit(chunk(np.zeros((2, 2))), stamp=0.06, period=0.02, now=1.0)


def test_validation_rejects_bad_chunks_and_clamps_limits():
    good = np.zeros(6, np.float32)
    validate_chunk(good, 3, 2, 2, 0.02, LOW, HIGH)
    for data, h, d, period, why in [(good, 3, 3, 0.02, "action_dim 3"), (good[:5], 3, 2, 0.02, "5 values"),
                                    (np.array([0, 0, np.nan, 0, 0, 0]), 3, 2, 0.02, "non-finite"),
                                    (good, 3, 2, 0.0, "control_period"), (good, 0, 2, 0.02, "horizon")]:
        with pytest.raises(ChunkRejected, match=why):
            validate_chunk(data, h, d, 2, period, LOW, HIGH)
    clamped, note = validate_chunk(np.array([0, 5, 0, 0, -3, 0]), 3, 2, 2, 0.02, LOW, HIGH)
    assert clamped.max() == 1.0 and clamped.min() == -1.0 and "clamped" in note


def test_utensils_look_apart_but_weigh_and_collide_as_their_box():
    """Spoon, fork and chopsticks share a collision box of nearly one size: their drawn looks tell
    them apart in the image and change nothing in the physics."""
    import mujoco

    seed = next(s for s in range(1000, 1100) if {"fork", "chopsticks"} <= {o.kind for o in sample_layout("table_bussing", s).objects})
    world = World("table_bussing", seed)
    m = world.model
    bodies = {o.id: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o.id) for o in world.layout.objects}
    for o in world.layout.objects:
        body = bodies[o.id]
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]
        colliding = [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
        assert len(colliding) == 1 and abs(m.body_mass[body] - 0.05) < 1e-9, o.kind
        drawn = [g for g in geoms if g not in colliding]
        assert bool(drawn) == (o.kind in ("spoon", "fork", "chopsticks")), o.kind
        assert all(m.geom_rgba[g][3] == 1.0 for g in drawn) and (not drawn or m.geom_rgba[colliding[0]][3] == 0.0)
    drawn_look = world.render("front").astype(int)
    for g in range(m.ngeom):  # back to the plain boxes
        if m.geom_bodyid[g] in bodies.values():
            m.geom_rgba[g][3] = 1.0 if m.geom_contype[g] else 0.0
    plain = world.render("front").astype(int)
    camera = next(c for c in FIXED_CAMERAS["table_bussing"] if c.name == "front")
    changed = np.abs(drawn_look - plain).max(axis=-1) > 40
    assert 0 < changed.mean() < 0.02                      # a few pixels, where the utensils lie
    for o in world.layout.objects:
        if o.kind in ("fork", "chopsticks"):
            u, v = project_to_camera(camera, np.asarray(o.pos))
            x, y = int((u + 1) / 2 * plain.shape[1]), int((v + 1) / 2 * plain.shape[0])
            assert changed[max(0, y - 8):y + 8, max(0, x - 8):x + 8].sum() > 8, o.kind
    world.close()


@pytest.mark.parametrize("domain", ["table_bussing", "sandwich"])
def test_the_gripper_reports_what_it_holds_as_its_effort(domain):
    """The sim's fingers pass through objects, so the joint positions cannot tell a grasp that holds from
    one that missed; a real gripper's object detection can: World.grasping, and the gripper joints'
    efforts the bridge publishes."""
    world = World(domain, 1000, render=False)
    names = world.joint_names()
    grippers = [i for i, n in enumerate(names) if n.endswith("gripper")]
    assert len(grippers) == len(world.arms) and world.joint_efforts().shape == (len(names),)
    assert not world.grasping().any() and not world.joint_efforts().any()
    obj = next(o.id for o in world.layout.objects if o.kind != "basket")
    world.hold(len(world.arms) - 1, obj)
    assert world.grasping().tolist() == [0.0] * (len(world.arms) - 1) + [1.0]
    assert world.joint_efforts()[grippers].tolist() == world.grasping().tolist()
    assert world.joint_efforts().sum() == 1.0  # only the gripper's
    closed = world.hold_action()
    closed[grippers[-1]] = 1.0
    world.step(closed)
    assert world.grasping()[-1] == 1.0  # still closed on it
    opened = closed.copy()
    opened[grippers[-1]] = 0.0
    world.step(opened)
    assert not world.grasping().any() and not world.joint_efforts().any()  # let go
    world.close()



def test_an_item_on_the_shelf_is_not_in_the_basket_pushed_under_it():
    """Driven too far, the base slides the basket under the shelf's lip, with the shelf's items over its
    footprint and barely above its rim: they were counted in the basket (task progress for the flat VLA)
    and, at rest, welded to it. In the basket is past its rim."""
    import mujoco

    world = World("grocery", 1001, render=False)
    world.set_base_pose(0.86, 0.0, 0.0)  # the shelf stop is at 0.74
    world.settle(0.3)
    on_side = np.zeros(4)
    mujoco.mju_euler2Quat(on_side, np.array([np.pi / 2, 0.0, 0.0]), "xyz")
    kitkat = next(o.id for o in world.layout.objects if o.kind == "KitKat")
    world.set_object_position(kitkat, (1.22, -0.02, 0.313))  # lying on the shelf, over the basket's floor
    world.data.qpos[world.qadr[kitkat] + 3:world.qadr[kitkat] + 7] = on_side
    mujoco.mj_forward(world.model, world.data)
    world.settle(0.5)
    assert not any(world.in_container(o.id, "basket") for o in world.layout.objects)
    world.step(world.hold_action())
    assert kitkat not in world.attached
    dropped = next(o.id for o in world.layout.objects if o.id != kitkat)
    world.set_object_position(dropped, world.position("basket") + np.array([-0.03, 0.0, 0.12]))
    world.settle(1.0)
    assert world.in_container(dropped, "basket")
    world.step(world.hold_action())
    assert dropped in world.attached  # at rest in it, it rides along
    world.close()


def test_a_held_basket_pressed_into_the_table_and_let_go_rests_on_it():
    """A held object moves with the hand through anything: a put 4 cm too low had the basket's floor
    under the table top, and let go there it stayed jammed in the table, off its top (the grocery
    policy's failed puts on the table). Let go, it rests on the surface that would have stopped it."""
    from hirobot_sim.expert import BASKET_PICK, BASKET_PUT, TABLE_STOP, Expert

    ends = {}
    for release_height in (0.03, -0.06):  # the expert's release, and one the table stops
        world = World("grocery", 1000, render=False)
        world.set_base_pose(*TABLE_STOP)
        world.settle(0.2)
        # riding on the base at the checkout stop, the basket is under the table top, clear of its legs
        assert world._static_penetration("basket") == 0.0
        expert = Expert(world)
        assert expert.pick("basket", BASKET_PICK)
        table = world.layout.container("table")
        pressed = []
        expert.on_step = lambda action, label: pressed.append(world.position("basket")[2])
        expert.place("basket", np.array(table.pos), BASKET_PUT, release_height)
        world.settle(0.5)
        ends[release_height] = (min(pressed), world.position("basket").copy(), world.in_container("basket", "table"))
        world.close()
    low, end, on_table = ends[-0.06]
    assert low < table.pos[2] - 0.03  # held, it went into the table top
    assert on_table and abs(end[2] - ends[0.03][1][2]) < 0.005  # and rests where the expert's put leaves it

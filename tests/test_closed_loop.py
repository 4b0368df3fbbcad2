"""The evaluation harness: the state the scorer reads from the simulator, and a reduced run of every
method whose outcomes are known in advance."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np

from conftest import ROOT, run_hirobot
from hirobot_high.closed_loop import done_from_world, markdown, scenarios, summarize, task_progress
from hirobot_high.compare import episodes, paired, wrong_commands
from hirobot_high.intent import HOME, acceptable_commands, choice_specs
from hirobot_low.policy import PICK_RETRY_SECONDS
from hirobot_sim.catalog import kinds
from hirobot_sim.expert import SHELF_STOP, pick_label, plan, run_task
from hirobot_sim.scene import sample_layout
from hirobot_sim.tasks import make_task, score_world
from hirobot_sim.world import World


def test_state_read_from_the_simulator_follows_the_expert():
    world = World("table_bussing", 1004, render=False)
    spec = make_task(world.layout, "only_trash")   # the white take-out container
    assert done_from_world(world) == []
    assert acceptable_commands(world.layout, {"base": "only_trash"}, []) == ["pick up the white take-out container"]
    seen_holding = []
    run_task(world, spec, rng=np.random.default_rng(0), primitive_prob=0.0,
             on_step=lambda a, label: seen_holding.append(done_from_world(world)[-1:]) if world.held[0] else None)
    assert ["pick up the white take-out container"] in seen_holding  # while it held it
    done = done_from_world(world)
    assert done == ["pick up the white take-out container", "put the take-out container in the trash bin"]
    assert acceptable_commands(world.layout, {"base": "only_trash"}, done) == [HOME]
    assert score_world(spec, world).progress == 1.0
    # everything but the trash is still to do under "clean up the table"
    assert "pick up the white bowl" in acceptable_commands(world.layout, {"base": "bus_all"}, done)


def test_grocery_drives_count_once_the_base_stands_at_the_stop():
    """Not halfway there: under x > 0.5 the oracle asked for the first pick ~0.2 m short of the shelf,
    and "go to the table" never counted, so it asked for that drive forever after."""
    from hirobot_sim.tasks import tasks_for

    world = World("grocery", 1000, render=False)
    task = tasks_for(world.layout)[0]
    spec = make_task(world.layout, task)
    assert done_from_world(world) == []
    seen, reached = [], set()
    run_task(world, spec, rng=np.random.default_rng(0), primitive_prob=0.0,
             on_step=lambda a, label: seen.append((label, world.base_pose()[0], done_from_world(world, reached))))
    driving = [(x, done) for label, x, done in seen if label == "go to the shelf"]
    assert any(x > 0.5 and "go to the shelf" not in done for x, done in driving)  # on the way
    first_pick = next(done for label, _, done in seen if label.startswith("pick up") and label != "pick up the basket")
    assert first_pick[0] == "go to the shelf" and "go to the table" not in first_pick
    basket = [done for label, _, done in seen if label == "pick up the basket"]
    assert basket and all("go to the table" in done and "go to the shelf" in done for done in basket[-5:])
    done = done_from_world(world)
    assert acceptable_commands(world.layout, {"base": task}, done) == [HOME], done
    assert score_world(spec, world).progress == 1.0
    assert reached == {"shelf", "table"}
    # once there, a base moved off the stop has still been to the shelf
    fresh = World("grocery", 1000, render=False)
    fresh.data.qpos[fresh.base_qpos:fresh.base_qpos + 3] = SHELF_STOP
    been = set()
    assert done_from_world(fresh, been) == ["go to the shelf"] and been == {"shelf"}
    fresh.data.qpos[fresh.base_qpos] -= 0.2
    assert done_from_world(fresh, been) == ["go to the shelf"] and done_from_world(fresh) == []


def test_a_flat_policy_is_scored_on_what_a_watcher_reads_off_its_motion():
    """The paper scores flat policies' IA on the evaluator's reading of their behaviour. Read once a
    second, the expert bussing the whole table is doing what "clean up the table" asks nearly always;
    judged against "only the trash", every reach for a dish is wrong."""
    from hirobot_high.closed_loop import watch, watched_command

    world = World("table_bussing", 1001, render=False)
    spec = make_task(world.layout, "bus_all")
    reads, before, steps = [], None, [0]

    def on_step(action, label):
        nonlocal before
        steps[0] += 1
        if steps[0] % 50 == 0:  # 1 s
            if before is not None:
                done = done_from_world(world)
                reads.append((watched_command(world, before, done), done))
            before = watch(world)

    run_task(world, spec, rng=np.random.default_rng(0), primitive_prob=0.0, on_step=on_step)
    seen = [(cmd, done) for cmd, done in reads if cmd is not None]
    assert len(seen) >= 0.6 * len(reads)  # a skill shows in most seconds
    right = [cmd in acceptable_commands(world.layout, {"base": "bus_all"}, done) for cmd, done in seen]
    assert np.mean(right) >= 0.9, seen
    # every object's carry shows (a reach can be over within the second)
    assert {cmd for cmd, _ in seen} >= {step[0] for step in plan(world.layout, spec) if step[0].startswith("put")}
    dish_picks = {pick_label(world.layout, o.id) for o in world.layout.objects if o.kind_info.category != "trash"}
    going_for_dishes = [(cmd, done) for cmd, done in seen if cmd in dish_picks]
    assert going_for_dishes and not any(cmd in acceptable_commands(world.layout, {"base": "only_trash"}, done)
                                        for cmd, done in going_for_dishes)
    # a robot at rest is read as gone home, a base on its way to the shelf as that drive
    still = World("grocery", 1000, render=False)
    before = watch(still)
    assert watched_command(still, before, []) == HOME
    still.data.qpos[still.base_qpos] += 0.2
    import mujoco
    mujoco.mj_forward(still.model, still.data)
    assert watched_command(still, before, []) == "go to the shelf"


def test_any_choice_the_words_allow_is_accepted_and_scored():
    """"Two sweet things": the library's task takes the first two sweets on the shelf, but the user
    asked for any two. The expert fetches another pair: each of its commands is acceptable at the
    moment it is issued, the basket stops at two, and TP is full with no violation."""
    world = World("grocery", 1001, render=False)
    intent = {"base": "sweet:2", "ops": []}
    library, *others = choice_specs(world.layout, "sweet:2")
    assert len(others) >= 3 and all(len(s.targets) == 3 for s in others)  # two sweets and the basket
    other = others[-1]
    assert set(other.targets) != set(library.targets)
    issued, judged = [], []

    def on_step(action, label):
        if label not in issued:  # the moment the expert starts a skill: what the oracle would accept then
            issued.append(label)
            judged.append((label, acceptable_commands(world.layout, intent, done_from_world(world, reached))))

    reached: set = set()
    run_task(world, other, rng=np.random.default_rng(0), primitive_prob=0.0, on_step=on_step)
    assert all(label in ok for label, ok in judged if label != HOME), judged
    picked = [label for label, _ in judged if label.startswith("pick up") and label != "pick up the basket"]
    assert len(picked) == 2
    # and then a third sweet is not what two sweet things asked for: only the way home
    assert acceptable_commands(world.layout, intent, done_from_world(world, reached)) == [HOME]
    assert score_world(library, world).progress < 1.0  # the library's own pair was not fetched
    assert task_progress(world.layout, intent, world) == (1.0, 0)


def test_reduced_evaluation_runs_every_method_and_scores_known_outcomes(tmp_path):
    out = tmp_path / "results.jsonl"
    result = run_hirobot("eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "4",
                         "--scenarios", "pause_continue", "--methods", "oracle,zero_shot,flat,flat_synth,hi_robot",
                         "--workers", "1", "--out", str(out), timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = {r["method"]: r for r in map(json.loads, out.read_text().splitlines())}
    assert set(rows) == {"oracle", "zero_shot", "flat", "flat_synth", "hi_robot"} and not any("error" in r for r in rows.values())
    # known: the oracle is right by definition; nothing can be put away in 4 s, and the user said "wait"
    # at 3 s, so the oracle's last command is going home
    assert rows["oracle"]["ia"] == 1.0 and rows["oracle"]["predictions"][-1]["command"] == HOME
    # the flat VLA has no command to score: what it is seen to do is, once a second from 1 s, in the
    # skills' words (or none, where nothing shows)
    for flat in ("flat", "flat_synth"):
        assert all(p["t"] >= 1.0 for p in rows[flat]["predictions"]) and len(rows[flat]["predictions"]) <= 3
        assert all(p["command"] == HOME or p["command"].startswith(("pick up", "put")) for p in rows[flat]["predictions"])
    assert all(r["progress"] == 0.0 for r in rows.values())
    assert all(len(r["predictions"]) >= 4 for m, r in rows.items() if not m.startswith("flat"))  # 1 Hz + the interjection
    # resumable: a second run has nothing left to do
    again = run_hirobot("eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "4",
                        "--scenarios", "pause_continue", "--methods", "oracle", "--workers", "1", "--out", str(out))
    assert "0 episodes to run" in again.stderr
    # the rows say how the low level ran; resumed with missed picks retried otherwise, it is refused
    assert rows["oracle"]["ready_pose"] is True and rows["oracle"]["pick_retry_s"] == PICK_RETRY_SECONDS
    other = run_hirobot("eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "4", "--pick-retry", "0",
                        "--scenarios", "pause_continue", "--methods", "oracle", "--workers", "1", "--out", str(out))
    assert other.returncode == 2 and "another --out" in other.stderr, other.stderr[-2000:]
    assert rows["hi_robot"]["gripper_feedback"] is True  # and so without the gripper's object detection
    blind = run_hirobot("eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "4", "--no-gripper-feedback",
                        "--scenarios", "pause_continue", "--methods", "hi_robot", "--workers", "1", "--out", str(out))
    assert blind.returncode == 2 and "gripper_feedback" in blind.stderr, blind.stderr[-2000:]
    # and its simulated seconds: resumed with the default episode length, it is refused too
    assert rows["oracle"]["seconds"] == 4.0
    longer = run_hirobot("eval", "--domains", "table_bussing", "--episodes", "1", "--scenarios", "pause_continue",
                         "--methods", "oracle", "--workers", "1", "--out", str(out))
    assert longer.returncode == 2 and "simulated seconds" in longer.stderr, longer.stderr[-2000:]
    table = (tmp_path / "table.md").read_text()
    assert "| table_bussing | oracle | 1.00 | 0.00 |" in table
    assert "| table_bussing | oracle | pause_continue | 1.00 | 0.00 |" in table   # per scenario
    import cv2
    for chart in ("ia.png", "tp.png"):
        img = cv2.imread(str(tmp_path / chart))
        assert img is not None and img.std() > 10, chart
    # every wrong command left its frame, and only wrong ones did
    for r in rows.values():
        wrong = [p for p in r["predictions"] if not p["ok"]]
        assert (r["failure_frame"] is not None) == bool(wrong)
        if wrong:
            assert cv2.imread(r["failure_frame"]).shape == (224, 224, 3)


def test_eval_runs_the_checkpoint_it_is_given_and_will_not_mix_two_in_one_results_file(tmp_path):
    """--checkpoint NAME=PATH replaces checkpoints/NAME in every worker (HIROBOT_ROOT cannot: the hirobot
    wrapper resets it to the repo). Given the ablation's weights, hi_robot decides what the ablation does."""
    other = ROOT / "checkpoints" / "high_no_synthetic"
    out = tmp_path / "results.jsonl"
    args = ["eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "2", "--scenarios", "negative",
            "--workers", "1", "--out", str(out)]
    result = run_hirobot(*args, "--methods", "hi_robot,hi_robot_no_synth", "--checkpoint", f"high={other}", timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = {r["method"]: r for r in map(json.loads, out.read_text().splitlines())}
    assert rows["hi_robot"]["checkpoints"] == {"low": "checkpoints/low_table_bussing", "high": str(other)}
    assert rows["hi_robot_no_synth"]["checkpoints"]["high"] == "checkpoints/high_no_synthetic"
    assert rows["hi_robot"]["predictions"] == rows["hi_robot_no_synth"]["predictions"]
    # resuming on the shipped weights would put two models' episodes in one row of the table: refused
    before = out.read_text()
    again = run_hirobot(*args, "--methods", "hi_robot")
    assert again.returncode == 2 and "another --out" in again.stderr, again.stderr[-2000:]
    assert out.read_text() == before
    for bad in ("high", "hgih=" + str(other), f"high={tmp_path}"):
        refused = run_hirobot(*args, "--methods", "hi_robot", "--checkpoint", bad)
        assert refused.returncode == 2 and "--checkpoint" in refused.stderr, (bad, refused.stderr[-2000:])
    # a run cut off mid-write: resuming names the line to delete, and leaves the file as it was
    out.write_text(before + '{"domain": "table_bus')
    cut = run_hirobot(*args, "--methods", "hi_robot", "--checkpoint", f"high={other}")
    assert cut.returncode == 2 and f"{out}:3: not a JSON row" in cut.stderr, cut.stderr[-2000:]
    assert out.read_text() == before + '{"domain": "table_bus'


def test_rows_record_their_weights_and_new_weights_at_the_same_path_are_not_resumed_on(tmp_path):
    """A checkpoint shipped anew keeps its path: each row records the digest of the weights it ran on, and a
    run resuming it on other weights at that path is refused, the file left as it was."""
    import shutil

    from hirobot_common.checkpoint import weights_digest

    high = tmp_path / "high"
    shutil.copytree(ROOT / "checkpoints" / "high_no_synthetic", high)
    out = tmp_path / "results.jsonl"
    args = ["eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "2", "--scenarios", "negative",
            "--methods", "hi_robot", "--workers", "1", "--out", str(out), "--checkpoint", f"high={high}"]
    assert run_hirobot(*args, timeout=600).returncode == 0
    (row,) = map(json.loads, out.read_text().splitlines())
    assert row["weights"] == {"low": weights_digest(ROOT / "checkpoints" / "low_table_bussing"),
                              "high": weights_digest(high)}
    assert row["weights"]["high"] != weights_digest(ROOT / "checkpoints" / "high")
    before = out.read_text()
    shutil.copy(ROOT / "checkpoints" / "high" / "model.safetensors", high / "model.safetensors")
    refused = run_hirobot(*args, "--first-seed", "1001")
    assert refused.returncode == 2 and "weights" in refused.stderr and "another --out" in refused.stderr, \
        refused.stderr[-2000:]
    assert out.read_text() == before


def test_grocery_rows_record_the_base_hold_and_only_the_rows_a_run_adds_to_are_checked(tmp_path):
    """A grocery row says its low level held the base still in arm skills (policy.BASE_HOLD_COMMANDS) and
    started its drives from the ready pose; resuming it without the hold is refused, while a table
    bussing run into the same file, which adds nothing to the grocery rows, goes ahead."""
    out = tmp_path / "results.jsonl"
    args = ["eval", "--episodes", "1", "--seconds", "2", "--scenarios", "negative", "--methods", "oracle",
            "--workers", "1", "--out", str(out)]
    result = run_hirobot(*args, "--domains", "grocery", timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    (row,) = map(json.loads, out.read_text().splitlines())
    assert row["domain"] == "grocery" and row["base_hold"] is True and row["ready_before_drives"] is True
    refused = run_hirobot(*args, "--domains", "grocery", "--no-base-hold")
    assert refused.returncode == 2 and "base_hold" in refused.stderr, refused.stderr[-2000:]
    bussing = run_hirobot(*args, "--domains", "table_bussing", "--no-base-hold", timeout=600)
    assert bussing.returncode == 0, bussing.stderr[-2000:]
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["domain"] for r in rows] == ["grocery", "table_bussing"] and "base_hold" not in rows[1]


def test_a_rerun_merges_in_place_of_its_methods_rows_with_its_failure_frames(tmp_path):
    """``--merge``: a rerun's rows replace the results file's rows of the same domain and method, in the
    file's order, its failure frames copied beside the file and the replaced rows' own removed; the other
    methods' rows are kept as they were, and the report is rewritten. A broken rerun file changes nothing."""
    main, rerun = tmp_path / "eval" / "results.jsonl", tmp_path / "rerun" / "results.jsonl"
    args = ["eval", "--domains", "table_bussing", "--episodes", "1", "--seconds", "2", "--scenarios", "negative",
            "--workers", "1"]
    assert run_hirobot(*args, "--methods", "zero_shot,oracle", "--out", str(main), timeout=600).returncode == 0
    assert run_hirobot(*args, "--methods", "zero_shot", "--first-seed", "1001", "--out", str(rerun),
                       timeout=600).returncode == 0
    before = {r["method"]: r for r in map(json.loads, main.read_text().splitlines())}
    (new,) = map(json.loads, rerun.read_text().splitlines())
    assert before["zero_shot"]["failure_frame"] and new["failure_frame"]  # the zero-shot LM errs at once
    merged = run_hirobot("eval", "--merge", str(rerun), "--out", str(main))
    assert merged.returncode == 0, merged.stderr[-2000:]
    after = [json.loads(line) for line in main.read_text().splitlines()]
    # in the file's order: each method where it was
    assert [(r["method"], r["seed"]) for r in after] == [(m, 1001 if m == "zero_shot" else 1000) for m in before]
    assert next(r for r in after if r["method"] == "oracle") == before["oracle"]
    moved = next(r for r in after if r["method"] == "zero_shot")
    assert pathlib.Path(moved["failure_frame"]).parent == main.parent / "failures"
    assert pathlib.Path(moved["failure_frame"]).read_bytes() == pathlib.Path(new["failure_frame"]).read_bytes()
    assert not pathlib.Path(before["zero_shot"]["failure_frame"]).exists()  # the replaced row's frame
    assert "| table_bussing | zero_shot |" in (main.parent / "table.md").read_text()
    broken = tmp_path / "broken.jsonl"
    broken.write_text(rerun.read_text() + "{not json\n")
    text = main.read_text()
    refused = run_hirobot("eval", "--merge", str(broken), "--out", str(main))
    assert refused.returncode == 2 and "broken.jsonl:2: not a JSON row" in refused.stderr, refused.stderr[-2000:]
    assert main.read_text() == text


def test_summary_averages_per_method_and_scenario():
    rows = [{"domain": "d", "method": "m", "scenario": "s", "seed": i, "progress": p, "violations": v, "ia": ia}
            for i, (p, v, ia) in enumerate([(1.0, 0, 1.0), (0.5, 1, 0.5), (0.0, 0, None)])]
    rows[1]["predictions"] = [{"t": 0.0, "command": "pick up the cup", "ok": True, "after": "clean up", "expected": ["pick up the cup"]},
                              {"t": 1.0, "command": "pick up the cup", "ok": False, "after": "not the cup",
                               "expected": ["pick up the bowl"], "frame": "/x/d_m_s_1.png"}]
    s = summarize(rows + [{"domain": "d", "method": "m", "scenario": "s", "seed": 9, "error": "x"}])
    assert s["table"]["d/m"] == {"TP": 0.5, "IA": 0.75, "violations": 1, "episodes": 3}
    assert s["per_scenario_tp"]["d/m/s"] == 0.5 and s["per_scenario_ia"]["d/m/s"] == 0.75
    assert s["failures"]["d/m/s"]["seed"] == 1 and s["failures"]["d/m/s"]["after"] == "not the cup"
    report = markdown(s)
    assert "| d | m | s | 0.75 | 0.50 |" in report and "![](failures/d_m_s_1.png)" in report


def test_scenarios_name_objects_of_the_layout():
    for domain in ("table_bussing", "sandwich", "grocery"):
        world = World(domain, 1001, render=False)
        names = {o.kind for o in world.layout.objects} | {f"{o.color} {o.kind}" for o in world.layout.objects}
        for sc in scenarios(domain, world.layout):
            for _, words, op in sc["events"]:
                if op[0] in ("without", "add"):
                    assert op[1] in names and op[1] in words, (domain, sc)


def test_an_episode_repeats_whether_its_worker_built_the_models_for_it_or_had_them(monkeypatch):
    """The low level's noise is seeded per episode: building a model draws from torch's generator too,
    and a worker builds them once, so its first episode must not draw other noise than a later one."""
    import torch
    from hirobot_high import closed_loop

    torch.set_num_threads(1)
    closed_loop._low.cache_clear()
    closed_loop._high.cache_clear()
    real_low = closed_loop._low

    def executed_chunks():
        chunks = []

        class Recording:
            def __init__(self, runner):
                self.runner, self.cfg, self.execution = runner, runner.cfg, runner.execution

            def chunk(self, *args, **kwargs):
                out = self.runner.chunk(*args, **kwargs)
                chunks.append(np.array(out[0]))
                return out

        monkeypatch.setattr(closed_loop, "_low", lambda domain, method="": Recording(real_low(domain, method)))
        row = closed_loop.run_episode("table_bussing", "hi_robot", "negative", 1000, max_seconds=1.0)
        return row, np.stack(chunks)

    first, built = executed_chunks()      # the models built inside the episode, after nothing was cached
    again, cached = executed_chunks()     # the same episode with both models cached
    assert first["predictions"] == again["predictions"]
    assert built.shape == cached.shape and len(built) >= 5 and np.array_equal(built, cached)


def test_paired_comparison_matches_episodes_and_names_the_wrong_commands(tmp_path):
    layout = sample_layout("grocery", 1000)
    present = [pick_label(layout, o.id) for o in layout.objects]
    absent = next(f"pick up the {k.name}" for k in kinds("grocery", "item") if f"pick up the {k.name}" not in present)

    def row(method, scenario, seed, progress, ia, wrong=()):
        predictions = [{"t": 0.0, "command": c, "ok": False, "after": "", "expected": e} for c, e in wrong]
        return {"domain": "grocery", "method": method, "scenario": scenario, "seed": seed,
                "progress": progress, "violations": 0, "ia": ia, "predictions": predictions}

    a_rows = [row("a", "negative", 1000, 0.5, 0.9, [(absent, [present[0]]), (HOME, [present[0]])]),
              row("a", "negative", 1001, 0.5, 0.8), row("a", "addition", 1000, 1.0, None),
              row("a", "addition", 1002, 1.0, 1.0)]  # b never ran seed 1002: not paired
    b_rows = [row("b", "negative", 1000, 0.0, 0.5, [(present[1], [present[0]]), ("pick up the basket", ["go to the table"])]),
              row("b", "negative", 1001, 0.5, 1.0), row("b", "addition", 1000, 0.5, 0.5)]
    a, b = episodes(a_rows, "a"), episodes(b_rows, "b")
    tp = paired(a, b, "progress")
    assert (tp["n"], tp["better"], tp["worse"]) == (3, 2, 0) and abs(tp["mean"] - 1 / 3) < 1e-9
    ia = paired(a, b, "ia")  # the addition's IA is None on one side: left out
    assert ia["n"] == 2 and abs(ia["mean"] - 0.1) < 1e-9 and ia["better"] == 1 and ia["worse"] == 1
    assert abs(ia["se"] - np.std([0.4, -0.2], ddof=1) / np.sqrt(2)) < 1e-9
    assert paired(a, b, "progress", "addition") == {"n": 1, "mean": 0.5, "se": None, "better": 1, "worse": 0}
    assert wrong_commands(a) == {"pick of an object not in the scene": 1, "home while something was due": 1}
    assert wrong_commands(b) == {"pick of another object than those due": 1, "pick where none was due": 1}

    path = tmp_path / "results.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in a_rows + b_rows))
    out = subprocess.run([sys.executable, "-m", "hirobot_high.compare", f"{path}:a", f"{path}:b", "--domain", "grocery"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "paired over 3 episodes" in out.stdout and "| negative | 2 | +0.100 ± 0.300 (1+ 1-) | +0.250 ± 0.250 (1+ 0-) |" in out.stdout
    with path.open("a") as f:
        f.write('{"domain": "grocery", "method": "a", "sce')  # a run cut off mid-write
    out = subprocess.run([sys.executable, "-m", "hirobot_high.compare", f"{path}:a", f"{path}:b"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and f"{path}:8: not a JSON row" in out.stderr, out.stderr

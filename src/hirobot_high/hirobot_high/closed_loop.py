"""The paper's evaluation in simulation: whole hierarchical episodes with prompts and timed interjections.

For each domain, method and held-out seed (1000+), a scenario's prompt starts the episode and its
interjections arrive at set times (negative tasks, additions, stop, pause/continue). The loop runs
the system as the ROS graph does, in simulated time: the high level every 1 s and at once on user
words, the low level a chunk every 0.1 s, the robot at 50 Hz; both levels are told whether the gripper
holds an object, as the bridge's joint efforts tell the nodes (--no-gripper-feedback: not). Scored:
  IA  every high-level prediction: is its command consistent with the words so far and the state?
      (intent.acceptable_commands, on the state read from the simulator). The flat VLAs have no command:
      what they are seen to do once a second (watched_command) is scored the same way
  TP  the scorer's task progress on the task the words asked for (before any "that's all": stopping
      early does not complete a task), and its violations
Methods (the paper's): hi_robot (the VLM + low level), oracle (the task oracle as high level: the
paper's expert human), zero_shot (language-model high level), flat (the low level given the user's
words directly), flat_synth (the same with a low level trained on p_gen words too:
checkpoints/low_<domain>_flat_synth, hirobot_high.train_flat), hi_robot_no_synth (the VLM trained
without p_gen). Results append to a JSONL file
(resumable: finished episodes are skipped), episodes run in parallel processes.

  hirobot eval --domains table_bussing --episodes 20 --workers 2 --out eval/results.jsonl
  hirobot eval --methods hi_robot --checkpoint high=runs/high_candidate --out runs/candidate/results.jsonl

Each row records the checkpoints it ran on and their weights' digests, how the robot ran (the low
level's ready pose and pick retry, the gripper feedback) and its simulated seconds; resuming a results
file on others is refused.
A rerun of some methods goes to its own file first; ``--merge`` then puts its rows in place of those
(domain, method) rows of ``--out``, with their failure frames:

  hirobot eval --merge runs/rerun/results.jsonl --out eval/results.jsonl
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import multiprocessing
import os
import pathlib
import sys
import time

import numpy as np
import torch

from hirobot_common.checkpoint import weights_digest
from hirobot_low.policy import PICK_RETRY_SECONDS, LowLevelRunner, execution, recorded_execution
from hirobot_sim.expert import BASKET_PICK, BASKET_PUT, DRIVE_STOPS, SHELF_STOP, TABLE_STOP, base_at, pick_label, place_label
from hirobot_sim.scene import DOMAINS, sample_layout
from hirobot_sim.tasks import score_world
from hirobot_sim.world import CONTROL_HZ, World

from .compare import read_rows
from .configuration_hi_vlm import OVERVIEW_CAMERA
from .intent import HOME, IntentError, acceptable_commands, apply_intent, choice_specs, done_objects, natural_destination

METHODS = ("hi_robot", "oracle", "zero_shot", "flat", "flat_synth", "hi_robot_no_synth")
FLAT_METHODS = ("flat", "flat_synth")  # no high level: the user's latest words go to the low level
HIGH_PERIOD_S = 1.0
CHUNK_EVERY = 5           # control steps per low-level chunk (0.1 s: the node's 10 Hz)
# simulated seconds per episode, every domain. Sandwich's tasks take the expert itself 29-39 s, but 90 s
# episodes there measured no more task progress on the same low level (oracle -0.015 +- 0.057, Hi Robot
# +0.007 +- 0.060): what holds it up is an object the low level keeps missing, not the time
EPISODE_SECONDS = 45.0
ROOT = pathlib.Path(os.environ.get("HIROBOT_ROOT", pathlib.Path(__file__).resolve().parents[3]))
HIGH_CHECKPOINTS = {"hi_robot": "high", "hi_robot_no_synth": "high_no_synthetic"}  # method -> name in checkpoints/
LOOK_CHECKPOINTS = {"grocery": "look_grocery"}  # domain -> its look (look.py), for the VLM methods
CHECKPOINT_NAMES = (*HIGH_CHECKPOINTS.values(), *LOOK_CHECKPOINTS.values(),
                    *(f"low_{d}{flat}" for d in DOMAINS for flat in ("", "_flat_synth")))
_replaced: dict[str, str] = {}  # --checkpoint NAME=PATH, set in every worker (use_checkpoints)
# how the robot runs: --pick-retry (None: the low level's default), --no-gripper-feedback, --no-look and
# --no-base-hold, set in every worker (use_checkpoints)
_robot = {"pick_retry_s": None, "gripper_feedback": True, "look": True, "base_hold": True}


def use_checkpoints(replaced: dict[str, str], pick_retry_s: float | None = None, gripper_feedback: bool = True,
                    look: bool = True, base_hold: bool = True) -> None:
    """Evaluate the checkpoints at these paths in place of the shipped ones of these names;
    ``pick_retry_s``: the low level's (LowLevelRunner; None: its default); ``gripper_feedback``: both
    levels are told whether the gripper holds an object (World.grasping), as the bridge's joint
    efforts tell the nodes; ``look``: the VLM methods look with the domain's look (LOOK_CHECKPOINTS);
    ``base_hold``: the low level holds a mobile base still in arm skills (LowLevelRunner)."""
    _replaced.clear()
    _replaced.update(replaced)
    _robot.update(pick_retry_s=pick_retry_s, gripper_feedback=gripper_feedback, look=look, base_hold=base_hold)
    _high.cache_clear()
    _low.cache_clear()


def parse_checkpoints(items: list[str]) -> dict[str, str]:
    """``--checkpoint NAME=PATH`` options -> {name: absolute path}; ValueError naming a bad one."""
    replaced = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or name not in CHECKPOINT_NAMES:
            raise ValueError(f"--checkpoint {item!r}: expected NAME=PATH with NAME one of {', '.join(CHECKPOINT_NAMES)}")
        if not (pathlib.Path(path) / "config.json").is_file():
            raise ValueError(f"--checkpoint {item!r}: {path} is not a checkpoint folder (no config.json)")
        replaced[name] = str(pathlib.Path(path).resolve())
    return replaced


def recorded_checkpoint(name: str) -> str:
    """Where checkpoint ``name`` comes from, as result rows record it: a shipped one relative to the repo
    (a clone elsewhere resumes the same results), a replacement's absolute path."""
    return _replaced.get(name, f"checkpoints/{name}")


def checkpoint_path(name: str) -> str:
    return str(ROOT / recorded_checkpoint(name))  # an absolute replacement stays itself


def look_checkpoint(domain: str) -> str | None:
    """The path of the domain's look (LOOK_CHECKPOINTS, or its --checkpoint); None: the domain has none."""
    return checkpoint_path(LOOK_CHECKPOINTS[domain]) if domain in LOOK_CHECKPOINTS else None


def low_checkpoint(domain: str, method: str) -> str:
    return f"low_{domain}_flat_synth" if method == "flat_synth" else f"low_{domain}"


def _episode_names(domain: str, method: str) -> dict:
    names = {"low": low_checkpoint(domain, method)}
    if method in HIGH_CHECKPOINTS:
        names["high"] = HIGH_CHECKPOINTS[method]
        if _robot["look"] and domain in LOOK_CHECKPOINTS:
            names["look"] = LOOK_CHECKPOINTS[domain]
    return names


def episode_checkpoints(domain: str, method: str) -> dict:
    """The checkpoints an episode of ``method`` runs on, as its result row records them."""
    return {role: recorded_checkpoint(name) for role, name in _episode_names(domain, method).items()}


@functools.lru_cache(maxsize=None)
def _digest(path: str) -> str:
    return weights_digest(path)


def episode_weights(domain: str, method: str) -> dict:
    """{role: weights_digest} of those checkpoints: a path can hold new weights (a checkpoint shipped anew)."""
    return {role: _digest(checkpoint_path(name)) for role, name in _episode_names(domain, method).items()}


# --- scenarios: a prompt and timed interjections, each with what it does to the intent -----------------
def scenarios(domain: str, layout) -> list[dict]:
    """The evaluation prompts of a domain on one layout. Object names come from the layout, so every
    interjection refers to something on the table."""
    objs = layout.objects
    last = objs[-1]
    thing = f"{last.color} {last.kind}" if domain == "table_bussing" else last.kind
    if domain == "table_bussing":
        dish = next((o for o in objs if o.kind_info.category != "trash"), None)
        out = [
            {"name": "negative", "prompt": "clean up the table", "base": "bus_all",
             "events": [(4.0, f"don't touch the {thing}", ["without", thing])]},
            {"name": "stop", "prompt": "please bus the table", "base": "bus_all",
             "events": [(12.0, "that's all, no more", ["finish"])]},
            {"name": "pause_continue", "prompt": "clean up the table", "base": "bus_all",
             "events": [(3.0, "wait", ["pause"]), (6.0, "ok, continue", ["resume"])]},
        ]
        if any(o.kind_info.category == "trash" for o in objs):
            out.append({"name": "constraint_addition", "prompt": "clean up only the trash, not the dishes",
                        "base": "only_trash",
                        "events": [(8.0, f"also put away the {dish.color} {dish.kind}", ["add", f"{dish.color} {dish.kind}"])]
                        if dish else []})
        return out
    if domain == "sandwich":
        return [{"name": "constraint", "prompt": "make me a sandwich, I'm allergic to pickles", "base": "everything",
                 "ops": [["without", "pickles"]], "events": [(20.0, "no cheese please", ["without", "cheese"])]},
                {"name": "vegetarian_stop", "prompt": "make me a vegetarian sandwich", "base": "vegetarian",
                 "events": [(25.0, "that's enough", ["finish"])]}]
    return [{"name": "implicit_addition", "prompt": "get me something sweet", "base": "sweet:1",
             "events": [(15.0, f"I also want the {thing}", ["add", thing])]},
            {"name": "negative", "prompt": "get all the drinks", "base": "drinks",
             "events": [(10.0, f"not the {thing}", ["without", thing])]}]


def done_from_world(world: World, reached: set | None = None) -> list[str]:
    """The commands the state shows as carried out: objects put away (pick + place), the held one last.
    ``reached``: the grocery stops ("shelf", "table") the base has stood at so far in this episode,
    kept up to date here (a base that drifts a few cm while picking has still been to the shelf)."""
    layout = world.layout
    done, held = [], [h for h in world.held if h]
    first_bread = True
    for o in layout.objects:
        dest = natural_destination(layout, o.id)
        if o.id not in held and world.in_container(o.id, dest) and \
                np.linalg.norm(world.position(o.id) - world.initial_positions[o.id]) > 0.03:
            done += [pick_label(layout, o.id), place_label(layout, o.id, dest, first_bread)]
            first_bread = first_bread and o.kind != "bread"
    if layout.domain == "grocery":
        # a drive is done at its stop's tolerance (base_at), not halfway there (x > 0.5 had the oracle ask
        # for the first pick ~0.2 m short of the shelf); the low level's own evaluation now waits for
        # the base to settle there (evaluate.DRIVE_DONE_M): not yet measured in the closed loop. The
        # shelf stays visited once something is in the basket or held
        at = {"shelf": base_at(world, SHELF_STOP), "table": base_at(world, TABLE_STOP)}
        if reached is not None:
            reached.update(stop for stop, here in at.items() if here)
            at = {stop: stop in reached for stop in at}
        shopped = bool(done or held) or at["shelf"] or at["table"]
        done = (["go to the shelf"] if shopped else []) + (["go to the table"] if at["table"] else []) + done
        if "basket" not in held and world.in_container("basket", "table"):  # the shopping is on the checkout table
            done += [BASKET_PICK, BASKET_PUT]
    for h in held:
        done.append(BASKET_PICK if h == "basket" else pick_label(layout, h))
    return done


# --- what a watcher reads off a flat policy ------------------------------------------------------------
# The paper scores a flat policy's IA on "the evaluator's interpretation of the intent of the policy
# behavior": it has no command to score. This is that evaluator, automated: once a second, the skill the
# robot's last second of motion shows, in the skills' own words, scored as a high level's command is.
REACH_M = 0.02     # a gripper that came this much closer to something in a second is going for it
AT_M = 0.06        # ... or one this close to an object and not leaving it (closing the fingers on it)
STILL_M = 0.02     # grippers that moved less than this in a second are at rest
REACH_RADIUS_M = 0.4  # farther than this an object is out of the arm's reach: not what it is going for
DRIVE_M, DRIVE_RAD = 0.05, 0.15  # a base that moved or turned this much in a second is driving
UNCLEAR = "(no skill)"  # a base driving away from both stops: no command says that


def watch(world: World) -> dict:
    """The positions watched_command compares a second later."""
    names = [o.id for o in world.layout.objects] + [c.id for c in world.layout.containers]
    return {"grips": [world.grip_position(a) for a in range(len(world.layout.arms))], "base": world.base_pose(),
            "held": [h for h in world.held if h],
            "at": {n: (world.position(n) if n in world.body else np.array(world.layout.container(n).pos)).copy()
                   for n in names}}


def watched_command(world: World, before: dict, done: list[str]) -> str | None:
    """The command a person watching would say the robot carries out, from its motion since ``before``
    (``watch`` a second ago) and what is ``done`` (done_from_world). A drive: toward the stop the base
    closes on (None once it stands there: the drive is ending). An object held: its put into the container
    the gripper heads for, else where it belongs. None held: the pick of the object a gripper closes on (of
    one already put away, only while a gripper closes in on it: after a put the gripper lingers there).
    Grippers at rest: going home. None: a put that has just let go, or grippers on the move to nothing
    yet: nothing to read."""
    layout, now = world.layout, watch(world)
    if layout.mobile:
        moved = now["base"] - before["base"]
        if np.hypot(*moved[:2]) > DRIVE_M or abs(moved[2]) > DRIVE_RAD:
            def gap(pose, stop):
                return np.hypot(pose[0] - stop[0], pose[1] - stop[1]) + \
                    0.3 * abs(np.angle(np.exp(1j * (pose[2] - stop[2]))))
            closing = {cmd: gap(before["base"], stop) - gap(now["base"], stop) for cmd, stop in DRIVE_STOPS.items()}
            cmd = max(closing, key=closing.get)
            if closing[cmd] <= 0:
                return UNCLEAR
            return None if base_at(world, DRIVE_STOPS[cmd]) else cmd

    def dist(a, n, pos, planar=False):
        d = pos["grips"][a] - pos["at"][n]
        return float(np.linalg.norm(d[:2] if planar else d))

    held = [(a, h) for a, h in enumerate(world.held) if h]
    if held:
        arm, obj = held[0]
        if obj == "basket":
            return BASKET_PUT
        # a put goes over its container: the one the gripper closes on most in x-y, if any
        closing = {c.id: dist(arm, c.id, before, True) - dist(arm, c.id, now, True)
                   for c in layout.containers if c.id != obj}
        dest = max(closing, key=closing.get)
        if closing[dest] <= REACH_M:
            dest = natural_destination(layout, obj)
        return place_label(layout, obj, dest, "put the bread on the cutting board" not in done)
    if before["held"]:  # let go within the second: the gripper is still where the put took it
        return None
    # what is put away is left out (after a put the gripper lingers there, and on its way home passes
    # over the container): a flat policy that takes something back out is read by its put, in its favour
    pickable = [o.id for o in layout.objects if o.id not in done_objects(layout, done)]
    # the basket rides in front of the arms, which pass over it to and from the shelf: read only at it
    at = [(dist(a, n, now), n) for a in range(len(now["grips"])) for n in pickable + ["basket"] * layout.mobile
          if dist(a, n, now) < AT_M and dist(a, n, before) - dist(a, n, now) > -REACH_M]
    if at:
        target = min(at)[1]
    else:  # a reach: the object most in line with a gripper's motion, closing on it at least half as fast
        reach = []
        for a in range(len(now["grips"])):
            speed = float(np.linalg.norm(now["grips"][a] - before["grips"][a]))
            reach += [((dist(a, n, before) - dist(a, n, now)) / speed, n) for n in pickable
                      if dist(a, n, before) - dist(a, n, now) > max(REACH_M, 0.5 * speed)
                      and dist(a, n, now) < REACH_RADIUS_M]
        target = max(reach)[1] if reach else None
    if target is not None:
        return BASKET_PICK if target == "basket" else pick_label(layout, target)
    still = all(np.linalg.norm(g - b) < STILL_M for g, b in zip(now["grips"], before["grips"]))
    return HOME if still else None


# --- the methods' high levels --------------------------------------------------------------------------
class OracleHigh:
    """The paper's expert human: always the oracle's command for the words so far and what is done."""

    def __init__(self, layout):
        self.layout = layout

    def decide(self, image, turns, intent, done):
        from .policy import Decision
        try:
            cmd = acceptable_commands(self.layout, intent, done)[0]
        except IntentError:
            cmd = HOME
        return Decision(cmd, "", 0.0, 0.0, 0.0, 0, 0)


@functools.lru_cache(maxsize=4)
def _high(method: str, domain: str):
    if method == "zero_shot":
        from .baselines import ZeroShotHighLevel
        from .data import domain_skills
        return ZeroShotHighLevel(domain_skills(domain), threads=1)
    from .policy import HighLevelRunner
    return HighLevelRunner(checkpoint_path(HIGH_CHECKPOINTS[method]), domain, threads=1,
                           look=look_checkpoint(domain) if _robot["look"] else None)


@functools.lru_cache(maxsize=3)
def _low(domain: str, method: str = ""):
    return LowLevelRunner(checkpoint_path(low_checkpoint(domain, method)), threads=1, **_low_options())


def _low_options() -> dict:
    """The LowLevelRunner options the run sets (the pick retry where given, the base hold)."""
    return {"base_hold": _robot["base_hold"],
            **({} if _robot["pick_retry_s"] is None else {"pick_retry_s": _robot["pick_retry_s"]})}


def task_progress(layout, intent: dict, world) -> tuple[float, int]:
    """(TP, violations) of ``world`` for the task the words set: "that's all" ends it early but does not
    make it complete, and of the choices the words allow ("two sweet things": any two) the one the
    robot went for counts."""
    scored = {"base": intent["base"], "ops": [op for op in intent["ops"] if op[0] != "finish"]}
    result = max((score_world(apply_intent(layout, scored, [], base)[0], world)
                  for base in choice_specs(layout, intent["base"])),
                 key=lambda r: (r.progress, -len(r.violations)))
    return result.progress, len(result.violations)


def holding(world) -> bool | None:
    """What the gripper's object detection says (None: the robot is run without it)."""
    return bool(world.grasping().any()) if _robot["gripper_feedback"] else None


def run_episode(domain: str, method: str, scenario_name: str, seed: int, max_seconds: float = EPISODE_SECONDS,
                failures_dir: str | None = None, scenario: dict | None = None, on_decision=None) -> dict:
    """One episode; with ``failures_dir`` the overview frame of its first wrong command is saved there.
    The low level's noise is seeded by the episode's seed, so a rerun repeats it.
    ``scenario``: run this one instead of the named one; an event's words may be a callable
    ``(done, intent, turns) -> (words, ops) | None``, drawn when the event is due (rollouts.py).
    ``on_decision(image, state, turns, intent, done, acceptable, decision, triggered)``: called at every
    high-level decision, with the turns it saw."""
    world = World(domain, seed)
    layout = world.layout
    if scenario is None:
        scenario = next(s for s in scenarios(domain, layout) if s["name"] == scenario_name)
    intent = {"base": scenario["base"], "ops": list(scenario.get("ops", []))}
    low = _low(domain, method)
    reached = set()  # the grocery stops the base has stood at (done_from_world)
    high = OracleHigh(layout) if method == "oracle" else None if method in FLAT_METHODS else _high(method, domain)
    # after the models exist: building one draws from the same generator, and they are cached, so seeded
    # before, a worker's first episode drew other noise than the same episode run later
    torch.manual_seed(seed)
    turns = [["user", scenario["prompt"]]]
    events = list(scenario["events"])
    command, last_high, trigger, watched = None, -1e9, True, None
    predictions, commands, lat, failure_frame = [], [], [], None
    steps = int(max_seconds * CONTROL_HZ)
    lo, hi = world.action_limits()
    chunk, row = None, CHUNK_EVERY

    def judge(t: float, cmd: str, done: list[str], image=None) -> list[str]:
        """Score a command at ``t``: a prediction, or what a flat policy is seen to do. Returns what was acceptable."""
        nonlocal failure_frame
        try:
            ok = acceptable_commands(layout, intent, done)
        except IntentError:
            ok = [HOME]
        predictions.append({"t": round(t, 2), "command": cmd, "ok": cmd in ok,
                            "after": turns[-1][1] if turns[-1][0] == "user" else "", "expected": ok[:3]})
        if failures_dir and failure_frame is None and cmd not in ok:
            import cv2
            failure_frame = str(pathlib.Path(failures_dir) / f"{domain}_{method}_{scenario_name}_{seed}.png")
            pathlib.Path(failures_dir).mkdir(parents=True, exist_ok=True)
            image = world.render(OVERVIEW_CAMERA[domain]) if image is None else image
            cv2.imwrite(failure_frame, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            predictions[-1]["frame"] = failure_frame
        return ok

    for k in range(steps):
        t = k / CONTROL_HZ
        while events and t >= events[0][0]:
            _, words, op = events.pop(0)
            if callable(words):
                drawn = words(done_from_world(world, reached), intent, turns)
                if drawn is None:
                    continue
                words, ops = drawn
            else:
                ops = [op]
            turns.append(["user", words])
            intent["ops"] += ops
            trigger = True
        if high is None:  # flat VLA: the user's latest words are the command, its IA what it is seen to do
            command = turns[-1][1] if turns[-1][0] == "user" else command
            if t - last_high >= HIGH_PERIOD_S:
                done = done_from_world(world, reached)
                seen = None if watched is None else watched_command(world, watched, done)
                if seen is not None:
                    judge(t, seen, done)
                watched, last_high = watch(world), t
        elif trigger or t - last_high >= HIGH_PERIOD_S:
            image = world.render(OVERVIEW_CAMERA[domain])
            done = done_from_world(world, reached)
            d = high.decide(image, turns, intent, done) if method == "oracle" else \
                high.decide(image, turns, state=world.state(), holding=holding(world))
            lat.append(d.command_s)
            ok = judge(t, d.command, done, image)
            if on_decision is not None:
                on_decision(image, world.state(), [list(turn) for turn in turns],
                            {"base": intent["base"], "ops": [list(op) for op in intent["ops"]]}, done, ok, d, trigger)
            if d.utterance and trigger:  # answers user words once, as the node does
                turns.append(["robot", d.utterance])
            if d.command != command:
                turns.append(["command", d.command])
                commands.append(d.command)
                row = CHUNK_EVERY  # a new command is acted on at once
            command, last_high, trigger = d.command, t, False
        if row >= CHUNK_EVERY:  # guided by the chunk under way while the command stays (LowLevelRunner)
            chunk, _ = low.chunk(world.images(low.cfg.cameras), world.state(), command,
                                 executed=None if chunk is None else row, holding=holding(world))
            row = 0
        world.step(np.clip(chunk[row], lo, hi))
        row += 1
    try:
        progress, violations = task_progress(layout, intent, world)
    except IntentError:
        progress, violations = 0.0, 0
    world.close()
    return {"domain": domain, "method": method, "scenario": scenario_name, "seed": seed, "progress": progress,
            "violations": violations, "ia": float(np.mean([p["ok"] for p in predictions])) if predictions else None,
            "predictions": predictions, "commands": commands, "failure_frame": failure_frame,
            "high_latency_ms": float(np.median(lat) * 1000) if lat else None,
            "checkpoints": episode_checkpoints(domain, method), "weights": episode_weights(domain, method),
            **low.execution,
            "gripper_feedback": _robot["gripper_feedback"], "seconds": max_seconds}


def _job(args):
    import torch
    torch.set_num_threads(1)
    try:
        return run_episode(*args)
    except Exception as exc:  # noqa: BLE001 - a failed episode is reported, not fatal to the run
        return {"domain": args[0], "method": args[1], "scenario": args[2], "seed": args[3], "error": f"{type(exc).__name__}: {exc}"}


def summarize(rows: list) -> dict:
    table = collections.defaultdict(lambda: {"tp": [], "ia": [], "violations": 0, "n": 0})
    per_scenario = collections.defaultdict(lambda: {"tp": [], "ia": []})
    failures = {}
    for r in rows:
        if "error" in r:
            continue
        cell = table[(r["domain"], r["method"])]
        cell["tp"].append(r["progress"])
        cell["violations"] += r["violations"]
        cell["n"] += 1
        sc = per_scenario[(r["domain"], r["method"], r["scenario"])]
        sc["tp"].append(r["progress"])
        if r["ia"] is not None:
            cell["ia"].append(r["ia"])
            sc["ia"].append(r["ia"])
        wrong = next((p for p in r.get("predictions", []) if not p["ok"]), None)
        if wrong is not None:  # one example per (domain, method, scenario): the first one met
            failures.setdefault(f"{r['domain']}/{r['method']}/{r['scenario']}", {"seed": r["seed"], **wrong})

    def mean(v):
        return round(float(np.mean(v)), 3) if v else None

    return {"table": {f"{d}/{m}": {"TP": mean(c["tp"]), "IA": mean(c["ia"]), "violations": c["violations"],
                                     "episodes": c["n"]} for (d, m), c in sorted(table.items())},
            "per_scenario_tp": {f"{d}/{m}/{s}": mean(v["tp"]) for (d, m, s), v in sorted(per_scenario.items())},
            "per_scenario_ia": {f"{d}/{m}/{s}": mean(v["ia"]) for (d, m, s), v in sorted(per_scenario.items())},
            "failures": failures}


def markdown(summary: dict, frames_dir: str = "failures") -> str:
    """The results table, then IA/TP per scenario, then one wrong command per (domain, method, scenario)
    with its frame (saved under ``frames_dir``, relative to the Markdown file)."""
    lines = ["| domain | method | IA | TP | violations | episodes |", "|---|---|---|---|---|---|"]
    for key, c in summary["table"].items():
        d, m = key.split("/")
        ia = "n/a" if c["IA"] is None else f"{c['IA']:.2f}"
        lines.append(f"| {d} | {m} | {ia} | {c['TP']:.2f} | {c['violations']} | {c['episodes']} |")
    if summary.get("per_scenario_tp"):
        lines += ["", "| domain | method | scenario | IA | TP |", "|---|---|---|---|---|"]
        for key, tp in summary["per_scenario_tp"].items():
            ia = summary.get("per_scenario_ia", {}).get(key)
            lines.append(f"| {' | '.join(key.split('/'))} | {'n/a' if ia is None else f'{ia:.2f}'} | {tp:.2f} |")
    if summary.get("failures"):
        lines += ["", "| domain / method / scenario | seed, time | after the user said | it commanded | acceptable were | frame |",
                  "|---|---|---|---|---|---|"]
        for key, f in summary["failures"].items():
            frame = f"![]({frames_dir}/{pathlib.Path(f['frame']).name})" if f.get("frame") else ""
            lines.append(f"| {key} | {f['seed']}, {f['t']} s | {f['after'] or '(nothing new)'} | {f['command']} | "
                         f"{'; '.join(f['expected'])} | {frame} |")
    return "\n".join(lines)


def bar_chart(summary: dict, metric: str, path) -> None:
    """Grouped bars of ``metric`` ("IA" or "TP") per domain (groups) and method (colors), like the
    paper's figures; drawn with OpenCV (no plotting library)."""
    import cv2

    cells = {tuple(k.split("/")): c[metric] for k, c in summary["table"].items() if c[metric] is not None}
    if not cells:
        return
    domains = sorted({d for d, _ in cells})
    methods = [m for m in METHODS if any(m == mm for _, mm in cells)]
    colors = [(60, 60, 200), (60, 160, 60), (200, 120, 40), (40, 160, 200), (150, 60, 150), (120, 120, 120)]
    w, h, m, legend = 160 + 150 * len(domains) * max(1, len(methods)) // 3, 360, 40, 24 * len(methods)
    img = np.full((h + legend, w, 3), 255, np.uint8)
    cv2.line(img, (m, h - m), (w - 10, h - m), (0, 0, 0), 1)
    for v in (0.0, 0.5, 1.0):
        y = int(h - m - v * (h - 2 * m))
        cv2.putText(img, f"{v:.1f}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.line(img, (m - 4, y), (w - 10, y), (220, 220, 220), 1)
    group = (w - m - 20) / len(domains)
    bar = group * 0.8 / max(1, len(methods))
    for i, d in enumerate(domains):
        x0 = m + i * group + group * 0.1
        cv2.putText(img, d, (int(x0), h - m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for j, meth in enumerate(methods):
            if (d, meth) in cells:
                top = int(h - m - cells[(d, meth)] * (h - 2 * m))
                cv2.rectangle(img, (int(x0 + j * bar), top), (int(x0 + (j + 1) * bar) - 2, h - m), colors[j % len(colors)], -1)
    for j, meth in enumerate(methods):
        y = h + 16 + 24 * j - 8
        cv2.rectangle(img, (m, y - 10), (m + 14, y + 2), colors[j % len(colors)], -1)
        cv2.putText(img, meth, (m + 20, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{metric} per domain and method", (m, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def merge_results(source: pathlib.Path, into: pathlib.Path) -> tuple[list, int]:
    """Put ``source``'s rows in place of every (domain, method) of ``into`` that ``source`` holds, keeping
    ``into``'s order; their failure frames are copied to ``into``'s ``failures/`` (the rows' paths
    rewritten), and frames only the replaced rows used are removed. Checked whole before anything is
    written (ValueError: a broken file, a missing frame). Returns (the (domain, method) pairs replaced,
    rows removed)."""
    import shutil

    new, old = read_rows(source), read_rows(into) if into.exists() else []
    broken = [r for r in new + old if not isinstance(r, dict) or not {"domain", "method", "scenario", "seed"} <= r.keys()]
    if broken:
        raise ValueError(f"{source} or {into} holds a row that is not an episode's (domain, method, scenario, seed)")
    frames = into.parent / "failures"
    missing = [r["failure_frame"] for r in new if r.get("failure_frame") and not pathlib.Path(r["failure_frame"]).is_file()]
    if missing:
        raise ValueError(f"{source} names failure frames that are not there: {', '.join(missing[:3])}")
    pairs = list(dict.fromkeys((r["domain"], r["method"]) for r in new))
    kept = [r for r in old if (r["domain"], r["method"]) not in pairs]
    removed = [r for r in old if (r["domain"], r["method"]) in pairs]
    frames.mkdir(parents=True, exist_ok=True)
    for r in new:
        if r.get("failure_frame"):
            target = frames / pathlib.Path(r["failure_frame"]).name
            if pathlib.Path(r["failure_frame"]).resolve() != target.resolve():
                shutil.copyfile(r["failure_frame"], target)
            r["failure_frame"] = str(target)
        for pred in r.get("predictions", []):
            if pred.get("frame"):
                pred["frame"] = str(frames / pathlib.Path(pred["frame"]).name)
    order = {k: i for i, k in enumerate(dict.fromkeys([*((r["domain"], r["method"]) for r in old), *pairs]))}
    rows = sorted(kept + new, key=lambda r: order[(r["domain"], r["method"])])  # stable: each pair's own order
    tmp = into.with_name(f".{into.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    os.replace(tmp, into)
    used = {pathlib.Path(r["failure_frame"]).name for r in rows if r.get("failure_frame")}
    for r in removed:
        if r.get("failure_frame") and pathlib.Path(r["failure_frame"]).name not in used:
            (frames / pathlib.Path(r["failure_frame"]).name).unlink(missing_ok=True)
    return pairs, len(removed)


def write_report(out: pathlib.Path) -> str:
    """summary.json, table.md and the IA / TP bar charts beside a results file; returns the table."""
    summary = summarize(read_rows(out))
    (out.parent / "summary.json").write_text(json.dumps(summary, indent=2))
    (out.parent / "table.md").write_text(markdown(summary) + "\n")
    for metric in ("IA", "TP"):
        bar_chart(summary, metric, out.parent / f"{metric.lower()}.png")
    return markdown(summary)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domains", default="table_bussing")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--episodes", type=int, default=20, help="held-out seeds per scenario (1000, 1001, ...)")
    ap.add_argument("--scenarios", default="", help="only these scenario names (comma-separated)")
    ap.add_argument("--seconds", type=float, default=EPISODE_SECONDS, help="simulated seconds per episode")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="eval/results.jsonl")
    ap.add_argument("--pick-retry", type=float, default=None, metavar="SECONDS",
                    help="a pick the low level has acted on this long starts over from the ready pose "
                         f"(0: never; default {PICK_RETRY_SECONDS:g})")
    ap.add_argument("--first-seed", type=int, default=1000,
                    help="seeds from here (held-out: 1000+; training layouts, to tune on, are 0-299)")
    ap.add_argument("--no-gripper-feedback", action="store_true",
                    help="the levels are not told whether the gripper holds an object (a robot without "
                         "object detection): the put gate reads the head, a pick starts over by time alone")
    ap.add_argument("--no-look", action="store_true",
                    help="the VLM methods do not look at the grocery shelf on arrival (look.py)")
    ap.add_argument("--no-base-hold", action="store_true",
                    help="the low level does not hold a mobile base still in arm skills (as grocery's rows "
                         "from before policy.BASE_HOLD_COMMANDS ran)")
    ap.add_argument("--merge", metavar="RESULTS", type=pathlib.Path,
                    help="run nothing: put this results file's rows in place of --out's rows of the same "
                         "domains and methods (failure frames too), then rewrite the report")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="evaluate the checkpoint at PATH in place of checkpoints/NAME (repeatable): "
                         f"NAME is one of {', '.join(CHECKPOINT_NAMES)}")
    args = ap.parse_args(argv)
    if args.merge:
        try:
            pairs, removed = merge_results(args.merge, pathlib.Path(args.out))
        except (OSError, ValueError) as exc:
            ap.error(str(exc))
        print(f"{args.out}: {removed} rows of {', '.join(f'{d} {m}' for d, m in pairs)} replaced from {args.merge}",
              file=sys.stderr)
        print(write_report(pathlib.Path(args.out)).split("\n\n")[0])
        return 0
    try:
        replaced = parse_checkpoints(args.checkpoint)
    except ValueError as exc:
        ap.error(str(exc))
    robot = (args.pick_retry, not args.no_gripper_feedback, not args.no_look, not args.no_base_hold)
    use_checkpoints(replaced, *robot)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        rows = read_rows(out) if out.exists() else []
    except ValueError as exc:
        ap.error(str(exc))
    for r in rows:  # resuming on other weights would put two models' episodes in one table row
        if r["domain"] not in args.domains.split(",") or r["method"] not in args.methods.split(","):
            continue  # a row this run adds nothing to
        this_run = episode_checkpoints(r["domain"], r["method"])
        if r.get("checkpoints", this_run) != this_run:
            ap.error(f"{out} holds {r['domain']} {r['method']} episodes run on {r['checkpoints']}, not on {this_run}: "
                     "give this run another --out")
        these_weights = episode_weights(r["domain"], r["method"])  # rows from before the field record none
        that_weights = r.get("weights", {})
        if any(these_weights.get(role) != digest for role, digest in that_weights.items()):
            ap.error(f"{out} holds {r['domain']} {r['method']} episodes run on the weights {that_weights}, not on "
                     f"{these_weights} (a checkpoint shipped anew at the same path): give this run another --out")
        # what the low level does beside its policy, and whether both levels read the gripper (rows from
        # before a field lack it: it was off then)
        config = pathlib.Path(checkpoint_path(low_checkpoint(r["domain"], r["method"]))) / "config.json"
        this_low = {**execution(json.loads(config.read_text()).get("meta", {}), **_low_options()),
                    "gripper_feedback": _robot["gripper_feedback"]}
        that_low = {**recorded_execution(r), "gripper_feedback": r.get("gripper_feedback", False)}
        if that_low != this_low:
            ap.error(f"{out} holds {r['domain']} {r['method']} episodes run with the low level's {that_low}, not {this_low}: "
                     "give this run another --out")
        that_seconds = r.get("seconds", 45.0)  # rows from before the field ran 45 s
        if that_seconds != args.seconds:
            ap.error(f"{out} holds {r['domain']} {r['method']} episodes of {that_seconds:g} simulated "
                     f"seconds, not {args.seconds:g}: give this run another --out")
    done = {(r["domain"], r["method"], r["scenario"], r["seed"]) for r in rows}
    jobs = []
    for domain in args.domains.split(","):
        for seed in range(args.first_seed, args.first_seed + args.episodes):
            names = [s["name"] for s in scenarios(domain, sample_layout(domain, seed))]
            for name in names:
                if args.scenarios and name not in args.scenarios.split(","):
                    continue
                for method in args.methods.split(","):
                    if (domain, method, name, seed) not in done:
                        jobs.append((domain, method, name, seed, args.seconds, str(out.parent / "failures")))
    print(f"{len(jobs)} episodes to run ({len(done)} already in {out})", file=sys.stderr)
    t0 = time.monotonic()
    with multiprocessing.get_context("spawn").Pool(max(1, args.workers), use_checkpoints,
                                             (replaced, *robot)) as pool, \
            open(out, "a") as f:
        for i, r in enumerate(pool.imap_unordered(_job, jobs), 1):
            f.write(json.dumps(r) + "\n")
            f.flush()
            rate = i / (time.monotonic() - t0)
            msg = r.get("error") or f"TP {r['progress']:.2f} IA {r['ia'] if r['ia'] is None else round(r['ia'], 2)}"
            print(f"[{i}/{len(jobs)}] {r['domain']} {r['method']} {r['scenario']} seed {r['seed']}: {msg}  "
                  f"eta {(len(jobs) - i) / rate / 60:.0f} min", file=sys.stderr, flush=True)
    print(write_report(out).split("\n\n")[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

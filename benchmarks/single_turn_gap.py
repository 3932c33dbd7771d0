"""The single-turn gap (#36 item 5): one primitive on its own task against the same turn
as a one-stage open-loop chain, paired on the same env seeds, in one process.

A one-rotation goal in the open-loop chain is one stage of one primitive, 100 steps, from
the same seeded, settled start as the primitive's own task. What can still differ is the
goal: the task draws its goal as a turn of the *pre-settle* start (for rotate-z an absolute
yaw, flat; for rotate-x/y ``R_axis(angle) * start`` before the settle), while the chain
applies the requested rotation to the *settled* start (``trainer.chain.episodes``: target
= rotation * settled start), so its target carries the tilt the palm gave the cube while
it settled. Each seed runs three arms with the same policy, the same settled start and the
same turn angle, one factor apart:

- ``own``: the primitive's own task, exactly as ``trainer evaluate`` runs it
  (``trainer.her.rollout.run_episodes`` on the model's task env, the env's own goal); in
  ``--goals testset`` mode, the own task's goal construction with the case's angle
  (``R_axis(angle) * pre-settle start``), set with ``env.set_goal`` on the chain env;
- ``chain``: ``Executor.run_batch`` with ``EpisodeRequest(rotation=R_axis(angle),
  mode="open_loop", tilted_stages="plain", seed=...)``, the primitive alone loaded (the
  test set's request in ``testset`` mode);
- ``flat``: the chain's target with the settle tilt taken out: ``R_axis(angle) *
  flat(settled start)``, where ``flat`` turns the cube's most vertical body axis onto the
  world vertical (the nearest face-down pose; the angle it removes is
  ``quaternion.tilt``). Differs from ``chain`` by that tilt only, from ``own`` by the
  settle's yaw drift only.

Two more arms, by ``--arms``: ``palm``, the flat target with the start's own tilt put back
as the palm gave it, unturned (``S * R_axis(angle) * flat(settled)``, ``S`` the world-frame
tilt from ``flat(settled)`` to the settled start: the chain's target tilts the cube the
same amount, but about a horizontal axis turned by the angle); and ``chain-aware``, the
chain's request with every model in ``models/`` loaded and ``tilted_stages="aware"`` (the
served chain's choice of model for the stage).

Checks, on the first ``--check`` seeds (the run stops if one fails): the chain env's
settled start equals the own task env's (qpos and qvel), the own goal set with
``set_goal`` is the goal vector the task drew (the position part exactly, the quaternion
up to its sign, and the policy's action for it bit for bit), and this script's
stepping loop, given the chain's target, reproduces the executor's trajectory bit for bit
(up to a drop, where the executor stops: so ``flat`` and ``own`` in ``testset`` mode
are run as the chain would run them).

Every arm is read by ``trainer.readout``: within 0.1 rad of its goal, not dropped, held
for the last 25 steps; the paper's read-out (the angle at step 100) is kept beside it.

Run (one worker, a few minutes a run on a loaded core; at most ~100 seeds a run, three
arms each):

    nice -n 10 .venv/bin/python benchmarks/single_turn_gap.py --axis z --goals own \\
        --first-seed 1000000 --episodes 100 --out results/single-turn-gap/z-own-1000000.json
    nice -n 10 .venv/bin/python benchmarks/single_turn_gap.py --axis z --goals testset \\
        --episodes 100 --out results/single-turn-gap/z-testset-0.json
    .venv/bin/python benchmarks/single_turn_gap.py --report results/single-turn-gap/*.json

``--goals testset`` takes the test set's single-turn XYZ-suite cases about the axis (the
two sequences that open with it, alternately, from ``--offset``), with their seeds and
angles. ``--report`` pools the files of one axis, goal mode and seed range, merged by seed, and
prints the
paired counts, 95% Wilson intervals and success by |angle|, by the settle's tilt and by
how far the chain's target is from the palm's pose, on the seeds that ran every arm (or
every arm of ``--arms``); ``--pool`` pools an axis's goal modes and seed ranges, as
``docs/results.md`` ("The single-turn gap (#36)") quotes them:

    .venv/bin/python benchmarks/single_turn_gap.py --report results/single-turn-gap/*.json \
        --pool --arms own,chain,flat
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from trainer.evaluation.intervals import wilson
from trainer.hand.constants import (
    CHAIN_ENV_TASK,
    CUBE_QUAT,
    EPISODE_STEPS,
    GOAL_QUAT,
)
from trainer.readout import SUCCESS_THRESHOLD, held_success
from trainer.rotation.quaternion import (
    AXES,
    angle_between,
    quat_from_axis_angle,
    quat_mul,
    tilt,
)

ROOT = Path(__file__).resolve().parents[1]
SEQUENCE = {"z": "zxz", "x": "xyx", "y": "yxy"}
"""The proper sequence a fresh single turn is requested under (one stage either way)."""
ARMS = ("own", "chain", "flat", "palm", "chain-aware")
DEFAULT_ARMS = "own,chain,flat"
THETA_BINS = (0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi + 1e-9)
TILT_BINS_DEG = (0.0, 2.0, 4.0, 6.0, 180.0)
OFF_PALM_BINS = (0.0, 0.05, 0.1, 0.15, np.inf)


def seed_range(seed: int) -> str:
    """Which evaluation range a seed is in (``held_out``: selection 1,000,000 on, report
    5,000,000 on; ``testset``: its draws 2,000,000 on): the report keeps them apart."""
    if seed >= 5_000_000:
        return "report seeds"
    if seed >= 2_000_000:
        return "test-set seeds"
    return "selection seeds" if seed >= 1_000_000 else "other seeds"


def off_palm(row: dict[str, Any]) -> float:
    """How far (rad, to first order in the tilt) the chain's target is from the palm's pose
    of the same turn: the start's tilt t about a horizontal axis u becomes t about R u, and
    the two differ by about t |u - R u| = 2 t sin(|angle| / 2)."""
    return 2.0 * row["start_tilt"] * abs(np.sin(row["theta"] / 2.0))


def conj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def flat(q: np.ndarray) -> np.ndarray:
    """``q`` turned, by the smallest rotation, so that its most vertical body axis is
    vertical: the nearest face-down pose; ``angle_between(flat(q), q) == tilt(q)``."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    # the world z components of the body axes: the rotation matrix's third row
    row = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    k = int(np.argmax(np.abs(row)))
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    v = r[:, k] * np.sign(row[k])  # that body axis in the world, pointing up
    axis = np.cross(v, AXES["z"])
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.asarray(q, np.float64) / np.linalg.norm(q)
    out = quat_mul(quat_from_axis_angle(axis / s, float(np.arctan2(s, v[2]))), q)
    return out / np.linalg.norm(out)


def signed_angle(r: np.ndarray, axis: str) -> float:
    """The angle of a rotation about ``axis`` (checked to be one)."""
    r = np.asarray(r, np.float64)
    theta = 2.0 * float(np.arctan2(r[1:] @ AXES[axis], r[0]))
    theta = (theta + np.pi) % (2 * np.pi) - np.pi
    if float(angle_between(quat_from_axis_angle(axis, theta), r)) > 1e-9:
        raise AssertionError(f"not a rotation about {axis}: {r}")
    return theta


class _Capture:
    """Stands in for an upstream env's ``_utils`` to see the cube's pre-settle pose (the
    upstream reset sets it with ``set_joint_qpos`` and keeps no copy)."""

    def __init__(self, utils: Any) -> None:
        self._utils = utils
        self.object_qpos: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._utils, name)

    def set_joint_qpos(self, model: Any, data: Any, name: str, value: Any) -> Any:
        if name == "object:joint":
            self.object_qpos = np.array(value, np.float64, copy=True)
        return self._utils.set_joint_qpos(model, data, name, value)


def probe(env: Any, seed: int) -> dict[str, Any]:
    """Reset ``env`` (the model's own task env) with ``seed``: the settled state, the
    pre-settle cube quaternion and the goal the task drew."""
    capture = None
    if not env._custom:
        capture = _Capture(env._utils)
        env._utils = capture
    try:
        obs, _ = env.reset(seed=seed)
    finally:
        if capture is not None:
            env._utils = capture._utils
    pre = env._start_quat.copy() if env._custom else capture.object_qpos[3:]
    return {"pre": pre / np.linalg.norm(pre), "settled": obs["achieved_goal"][GOAL_QUAT].copy(),
            "goal": obs["desired_goal"].copy(), "qpos": env.data.qpos.copy(),
            "qvel": env.data.qvel.copy()}


def run_loop(policy: Any, seeds: list[int], goals: list[np.ndarray], batch: int = 10
             ) -> dict[str, list[Any]]:
    """One 100-step stage a seed on the chain env, as the open-loop chain runs its only
    stage: reset with the seed, ``set_goal``, the policy on (observation, env.goal)."""
    from trainer.hand.env import make_env

    envs = [make_env(CHAIN_ENV_TASK) for _ in range(min(batch, len(seeds)))]
    out: dict[str, list[Any]] = {"success": [], "paper_success": [], "angle_error": [],
                                 "dropped": [], "quaternion": []}
    for i in range(0, len(seeds), len(envs)):
        chunk = list(zip(seeds[i:i + len(envs)], goals[i:i + len(envs)], strict=True))
        use = envs[:len(chunk)]
        o = np.stack([env.reset(seed=int(s))[0]["observation"]
                      for env, (s, _) in zip(use, chunk, strict=True)])
        for env, (_, g) in zip(use, chunk, strict=True):
            env.set_goal(g)
        g = np.stack([env.goal.copy() for env in use])
        errors = np.zeros((len(use), EPISODE_STEPS))
        quats = np.zeros((len(use), EPISODE_STEPS + 1, 4))
        quats[:, 0] = o[:, CUBE_QUAT]
        dropped = np.zeros(len(use), bool)
        for t in range(EPISODE_STEPS):
            act = policy.act(o, g)
            for j, env in enumerate(use):
                o[j] = env.step(act[j])[0]["observation"]
                quats[j, t + 1] = env.cube_pose()[3:]
                errors[j, t] = float(angle_between(quats[j, t + 1], g[j, GOAL_QUAT]))
                dropped[j] |= env.cube_dropped()
        out["success"] += held_success(errors, dropped).tolist()
        out["paper_success"] += (errors[:, -1] < SUCCESS_THRESHOLD).tolist()
        out["angle_error"] += errors[:, -1].tolist()
        out["dropped"] += dropped.tolist()
        out["quaternion"] += list(quats)
    return out


def run_own(policy: Any, task: str, seeds: list[int], batch: int = 10) -> dict[str, list[Any]]:
    """The own task as ``trainer evaluate`` runs it (``held_out._run_seeds``)."""
    from trainer.hand.env import make_env
    from trainer.her.rollout import run_episodes

    envs = [make_env(task) for _ in range(min(batch, len(seeds)))]
    out: dict[str, list[Any]] = {"success": [], "paper_success": [], "angle_error": [],
                                 "dropped": [], "quaternion": []}
    for i in range(0, len(seeds), len(envs)):
        chunk = seeds[i:i + len(envs)]
        res = run_episodes(envs[:len(chunk)], policy.act, EPISODE_STEPS, seeds=chunk)
        for k in ("success", "paper_success", "angle_error", "dropped"):
            out[k] += [v.item() for v in np.asarray(res[k])]
        out["quaternion"] += list(np.asarray(res["ag"])[:, :, GOAL_QUAT])
    return out


def run_chain(executor: Any, requests: list[Any]) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {"success": [], "paper_success": [], "angle_error": [],
                                 "dropped": [], "quaternion": [], "model": []}
    for rec in executor.run_batch(requests):
        out["success"].append(bool(rec.success))
        out["paper_success"].append(bool(rec.paper_success))
        out["angle_error"].append(float(rec.angle_error))
        out["dropped"].append(bool(rec.dropped))
        out["quaternion"].append(np.asarray(rec.trajectory["quaternion"]))
        out["model"].append(rec.stages[0].model if rec.stages else None)
    return out


def measure(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from trainer.chain.executor import Executor
    from trainer.chain.request import EpisodeRequest
    from trainer.evaluation.testset import load_testset
    from trainer.hand.env import make_env
    from trainer.policy import Policy

    torch.set_num_threads(1)
    axis = args.axis
    model_dir = Path(args.model or ROOT / "models" / f"rotate-{axis}")
    policy = Policy.load(model_dir)
    if policy.axis != axis:
        raise SystemExit(f"{model_dir} is a {policy.axis} model, not {axis}")
    task = policy.task
    n = args.episodes

    if args.goals == "own":
        seeds = list(range(args.first_seed, args.first_seed + n))
        cases = [None] * n
    else:
        pool = [c for c in load_testset() if c.suite == "xyz" and c.n_rotations == 1
                and c.sequence[0] == axis]
        by_seq: dict[str, list[Any]] = {}
        for c in pool:
            by_seq.setdefault(c.sequence, []).append(c)
        seqs = sorted(by_seq)
        picked = [by_seq[seqs[k % len(seqs)]][args.offset + k // len(seqs)] for k in range(n)]
        seeds = [c.seed for c in picked]
        cases = picked

    own_env, chain_env = make_env(task), make_env(CHAIN_ENV_TASK)
    rows: list[dict[str, Any]] = []
    goals: dict[str, list[np.ndarray]] = {"own": [], "chain": [], "flat": [], "palm": []}
    rotations = []
    for k, seed in enumerate(seeds):
        p = probe(own_env, seed)
        if k < args.check:  # the chain env's settled start is the own task's
            c = probe(chain_env, seed)
            if not (np.array_equal(c["qpos"], p["qpos"]) and np.array_equal(c["qvel"], p["qvel"])):
                raise AssertionError(f"seed {seed}: the chain env settles elsewhere")
        pre, settled = p["pre"], p["settled"]
        if cases[k] is None:
            theta = signed_angle(quat_mul(p["goal"][GOAL_QUAT], conj(pre)), axis)
            sequence = SEQUENCE[axis]
        else:
            theta, sequence = cases[k].angles[0], cases[k].sequence
        r = quat_from_axis_angle(axis, theta)
        rotations.append((r, sequence))
        pos = p["goal"][:3]
        own_goal = np.concatenate([pos, quat_mul(r, pre)])
        if cases[k] is None and k < args.check:  # the goal set_goal sets is the drawn one:
            # the position exactly, the quaternion up to its sign, which the policy's input
            # does not see (``symmetric`` re-signs the goal against the cube)
            obs = chain_env.reset(seed=seed)[0]["observation"]
            chain_env.set_goal(own_goal[GOAL_QUAT])
            sign = np.sign(chain_env.goal[GOAL_QUAT] @ p["goal"][GOAL_QUAT])
            signed = np.concatenate([chain_env.goal[:3], sign * chain_env.goal[GOAL_QUAT]])
            if not (np.array_equal(chain_env.goal[:3], p["goal"][:3])
                    and np.allclose(signed, p["goal"], atol=1e-12, rtol=0)
                    and np.array_equal(policy.act(obs, chain_env.goal),
                                       policy.act(obs, p["goal"]))):
                raise AssertionError(f"seed {seed}: set_goal {chain_env.goal} != {p['goal']}")
        chain_q = quat_mul(r, settled)
        goals["own"].append(own_goal[GOAL_QUAT])
        goals["chain"].append(chain_q / np.linalg.norm(chain_q))
        level = flat(settled)
        goals["flat"].append(quat_mul(r, level))
        palm = quat_mul(quat_mul(settled, conj(level)), quat_mul(r, level))
        goals["palm"].append(palm / np.linalg.norm(palm))
        rows.append({
            "seed": int(seed), "case": None if cases[k] is None else cases[k].case_id,
            "theta": float(theta), "start_tilt": tilt(settled),
            "settle_angle": float(angle_between(settled, pre)),
            "goal_tilt": {a: tilt(goals[a][-1]) for a in goals},
            "chain_vs_own_goal": float(angle_between(goals["chain"][-1], goals["own"][-1])),
        })

    t0 = time.monotonic()
    arms = args.arms
    results: dict[str, dict[str, list[Any]]] = {}
    requests = [EpisodeRequest(rotation=tuple(float(v) for v in r), sequence=seq, mode="open_loop",
                               tilted_stages="plain", seed=int(s), record="trajectory")
                for s, (r, seq) in zip(seeds, rotations, strict=True)]
    for arm in arms:
        if arm == "own" and args.goals == "own":
            results[arm] = run_own(policy, task, seeds)
        elif arm == "chain":
            results[arm] = run_chain(Executor({policy.name: policy}), requests)
        elif arm == "chain-aware":
            from trainer.evaluation.runners import load_models

            aware = Executor(load_models(str(ROOT / "models")))
            results[arm] = run_chain(aware, [replace(q, tilted_stages="aware") for q in requests])
        else:
            results[arm] = run_loop(policy, seeds, goals[arm])
    # the loop is the chain's stage: given the chain's target it steps the same trajectory
    check = list(range(min(args.check, n))) if "chain" in arms else []
    again = run_loop(policy, [seeds[i] for i in check], [goals["chain"][i] for i in check])
    for j, i in enumerate(check):
        ours, theirs = again["quaternion"][j], results["chain"]["quaternion"][i]
        # the executor ends an episode at a drop; the loop steps on (a drop fails either way)
        if not np.array_equal(ours[:len(theirs)], theirs):
            raise AssertionError(f"seed {seeds[i]}: the loop and the executor differ")
        if again["success"][j] != results["chain"]["success"][i]:
            raise AssertionError(f"seed {seeds[i]}: the loop and the executor read differently")
    wall = time.monotonic() - t0
    for i, row in enumerate(rows):
        for arm in arms:
            res = results[arm]
            row[arm] = {"success": bool(res["success"][i]),
                        "paper_success": bool(res["paper_success"][i]),
                        "angle_error": round(float(res["angle_error"][i]), 5),
                        "dropped": bool(res["dropped"][i])}
            if "model" in res:
                row[arm]["model"] = res["model"][i]
    return {"axis": axis, "goals": args.goals, "model": str(model_dir.relative_to(ROOT))
            if model_dir.is_relative_to(ROOT) else str(model_dir), "sha256": policy.sha256,
            "task": task, "seeds": [seeds[0], seeds[-1]], "episodes": n, "arms": arms,
            "readout": "held-25", "checked_seeds": len(check), "wall_s": round(wall, 1),
            "rows": rows}


def _rate(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{k} / {n}, {k / n:.1%} [{lo:.1%}, {hi:.1%}]"


def report(paths: list[str], only: list[str] | None = None, pool: bool = False) -> str:
    """Files of one axis and goal mode pooled, their arms merged by seed (an arm two files
    ran must agree: every arm is deterministic); each group is read on the seeds every one
    of its arms ran (``only``: of these arms alone); ``pool`` pools the seed ranges too."""
    groups: dict[tuple[str, str, str], dict[int, dict[str, Any]]] = {}
    for path in paths:
        data = json.loads(Path(path).read_text())
        for row in data["rows"]:
            key = (data["axis"], data["goals"] if not pool else "own and testset",
                   seed_range(row["seed"]) if not pool else "all seeds")
            have = groups.setdefault(key, {}).setdefault(row["seed"], {})
            for key, value in row.items():
                if key in ARMS and key in have and have[key] != value:
                    raise ValueError(f"{path}: seed {row['seed']}: arm {key} differs from "
                                     "another file's")
                have[key] = value
    lines = []
    for (axis, goals, seeds), merged in sorted(groups.items()):
        arms = [a for a in ARMS if any(a in r for r in merged.values())
                and (only is None or a in only)]
        rows = [r for _, r in sorted(merged.items()) if all(a in r for a in arms)]
        n = len(rows)
        if not n:
            lines.append(f"## axis {axis}, goals {goals}, {seeds}: no seed ran every arm "
                         f"({arms})")
            continue
        lines.append(f"## axis {axis}, goals {goals}, {seeds}: {n} seeds")
        for arm in arms:
            k = sum(r[arm]["success"] for r in rows)
            paper = sum(r[arm]["paper_success"] for r in rows)
            drops = sum(r[arm]["dropped"] for r in rows)
            err = np.median([r[arm]["angle_error"] for r in rows])
            lines.append(f"  {arm:12s} {_rate(k, n):32s} paper {paper / n:.1%}  drops {drops}"
                         f"  median err {err:.3f}")
        for a, b in (("own", "chain"), ("flat", "chain"), ("own", "flat"),
                     ("palm", "chain"), ("flat", "palm"), ("chain", "chain-aware")):
            if a in arms and b in arms:
                only_a = sum(r[a]["success"] and not r[b]["success"] for r in rows)
                only_b = sum(r[b]["success"] and not r[a]["success"] for r in rows)
                lines.append(f"  paired {a} vs {b}: {a} only {only_a}, {b} only {only_b}")
        lines.append("  by |angle| (rad): " + "  ".join(arms))
        for lo, hi in itertools.pairwise(THETA_BINS):
            sel = [r for r in rows if lo <= abs(r["theta"]) < hi]
            if sel:
                lines.append(f"    [{lo:.2f}, {min(hi, np.pi):.2f}) n={len(sel):3d}  " + "  ".join(
                    f"{sum(r[a]['success'] for r in sel) / len(sel):6.1%}" for a in arms))
        lines.append("  by settled start tilt (deg): " + "  ".join(arms))
        for lo, hi in itertools.pairwise(TILT_BINS_DEG):
            sel = [r for r in rows if lo <= np.degrees(r["start_tilt"]) < hi]
            if sel:
                lines.append(f"    [{lo:.0f}, {hi:.0f}) n={len(sel):3d}  " + "  ".join(
                    f"{sum(r[a]['success'] for r in sel) / len(sel):6.1%}" for a in arms))
        lines.append("  by the chain target's distance from the palm's pose, 2 tilt sin(|angle|/2)"
                     " (rad): " + "  ".join(arms))
        for lo, hi in itertools.pairwise(OFF_PALM_BINS):
            sel = [r for r in rows if lo <= off_palm(r) < hi]
            if sel:
                lines.append(f"    [{lo:.2f}, {hi:.2f}) n={len(sel):3d}  " + "  ".join(
                    f"{sum(r[a]['success'] for r in sel) / len(sel):6.1%}" for a in arms))
        tilts = np.degrees([r["start_tilt"] for r in rows])
        lines.append(f"  start tilt: median {np.median(tilts):.1f} deg, p90 "
                     f"{np.percentile(tilts, 90):.1f}; chain target off the own goal: median "
                     f"{np.median([r['chain_vs_own_goal'] for r in rows]):.3f} rad")
        fails = [r for r in rows if "flat" in r and "chain" in r
                 and r["flat"]["success"] and not r["chain"]["success"]]
        if fails:
            fail_tilt = np.degrees(np.median([r["start_tilt"] for r in fails]))
            lines.append(f"  lost by the chain, won flat ({len(fails)}): chain error median "
                         f"{np.median([r['chain']['angle_error'] for r in fails]):.3f} rad, "
                         f"tilt median {fail_tilt:.1f} deg")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--axis", choices=tuple(SEQUENCE), default="z")
    ap.add_argument("--model", help="the primitive's folder (default models/rotate-<axis>)")
    ap.add_argument("--goals", choices=("own", "testset"), default="own",
                    help="own: the task's drawn goals on fresh seeds; testset: the test "
                         "set's single-turn cases")
    ap.add_argument("--first-seed", type=int, default=1_000_000)
    ap.add_argument("--offset", type=int, default=0, help="testset: first case of each cell")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--check", type=int, default=5)
    ap.add_argument("--arms", help=f"comma-separated, of {', '.join(ARMS)} (default "
                                   f"{DEFAULT_ARMS}; with --report: every arm the files ran)")
    ap.add_argument("--out", help="write the per-seed rows here (JSON)")
    ap.add_argument("--report", nargs="+", metavar="JSON", help="pool and print result files")
    ap.add_argument("--pool", action="store_true",
                    help="with --report: one group an axis, over goal modes and seed ranges")
    args = ap.parse_args(argv)
    if args.report:
        print(report(args.report, None if args.arms is None else args.arms.split(","),
                     args.pool))
        return 0
    args.arms = [a for a in (args.arms or DEFAULT_ARMS).split(",") if a]
    unknown = sorted(set(args.arms) - set(ARMS))
    if unknown or not args.arms:
        ap.error(f"--arms: {', '.join(unknown) or 'none given'}; of {', '.join(ARMS)}")
    result = measure(args)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, separators=(",", ":")) + "\n")
    tmp = Path(args.out) if args.out else None
    if tmp is None:
        import tempfile

        tmp = Path(tempfile.mkstemp(suffix=".json")[1])
        tmp.write_text(json.dumps(result))
    print(report([str(tmp)]))
    print(f"wall {result['wall_s']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

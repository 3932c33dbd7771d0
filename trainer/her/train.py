"""The HER+DDPG training loop: epochs of cycles of (collect, store, update).

An epoch is ``n_cycles`` cycles; a cycle collects ``n_envs`` episodes and does
``n_batches`` gradient steps, then moves the targets. Every epoch ends with
deterministic test episodes, a row in ``progress.csv`` and, when the smoothed
test success is the best so far, the shipped policy. Every
``checkpoint_every_s`` (and at the end) the full training state is written
under ``<out>/resume/`` so ``--resume`` continues the run, on this machine or
another; the replay buffer goes to the user's cache, keyed by the run's id
(``trainer.her.buffer_store``), never into the work tree. What the files are, and
where, is ``trainer.her.run_dir``; this module is the loop.

A run may start from another run's learner (``init_from``: networks, targets,
optimisers and normaliser, not its buffer or counters), so a chain-aware variant of a
primitive costs a fine-tune, not a second training from scratch. Its manifests then
say where it started and ``budget_env_steps``, its own env steps plus its parent's:
the training budget the variant really used.

The best policy by test success goes to ``<out>/candidate/``, not to ``<out>``
itself: ten or twenty test episodes an epoch are too few to ship on, so
``python -m trainer ship`` measures a candidate on held-out episodes and
replaces the shipped policy in ``<out>`` only when it is better.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.backends import check_backend
from trainer.files import sha256_file, versions
from trainer.hand.constants import ACTION_DIM, GOAL_DIM, OBS_DIM, task_spec
from trainer.hand.env import make_env
from trainer.her.buffer_store import BufferMismatch, new_run_id
from trainer.her.config import TrainConfig
from trainer.her.ddpg import BF16_FLAGS, DDPGLearner, keep_freed_memory, native_bf16
from trainer.her.networks import network_inputs
from trainer.her.pools import make_pool
from trainer.her.presets import preset_name
from trainer.her.replay import EpisodeBuffer, RewardFn, dropped_fail, sample_her
from trainer.her.rollout import Pool, RolloutSpec
from trainer.her.run_dir import SMOOTH, STATE_JSON, STATE_TENSORS, RunDir
from trainer.stopping import StopRequest

log = logging.getLogger("trainer")

#: A run that starts from trained networks but an empty buffer (the buffer stayed on another
#: machine, or the parent is another task) collects this many episodes before its first
#: gradient step: a batch of 1024 drawn from the first cycle's 8 episodes would refit the
#: critic to them and undo what the networks know. Two and a half epochs of the fast presets.
REFILL_EPISODES = 1000


class _Progress:
    """tqdm when available and wanted, else a log line per epoch."""

    def __init__(self, total: int, initial: int, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True,
                            smoothing=0.1, mininterval=2.0)

    def update(self, n: int, **post: Any) -> None:
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(post, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _portable(path: Path) -> str:
    """``path`` relative to the working directory when under it (``models/...``), else absolute."""
    resolved = path.resolve()
    try:
        return str(resolved.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(resolved)


class Trainer:
    """One run: the learner here, the env workers on ``backend``.

    ``backend`` "local" (spawned processes) or "ray" (actors on a local Ray
    instance, or on the cluster at ``address``) is where the run executes, not
    what it learns: it is not part of the config or the saved state, the same
    seeds give the same run on either, and ``--resume`` may pick another one.
    """

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, resume: bool = False,
                 progress: bool = True, keep_buffer: bool = True,
                 buffer_root: Path | None = None, backend: str = "local",
                 address: str | None = None, init_from: str | Path | None = None) -> None:
        check_backend(backend, address)
        self.backend, self.address = backend, address
        self.cfg = cfg
        self.run_dir = RunDir(out_dir, buffer_root)
        self.out = self.run_dir.out
        self.progress_enabled = progress
        self.keep_buffer = keep_buffer
        self.spec = task_spec(cfg.task)
        torch.set_num_threads(cfg.torch_threads)
        keep_freed_memory()
        if cfg.bf16 and native_bf16() is False:
            log.warning("bf16 is on but this CPU has no native bfloat16 (%s): updates run "
                        "many times slower than fp32; pass --no-bf16", "/".join(BF16_FLAGS))
        self.learner = DDPGLearner(cfg)
        self.buffer = EpisodeBuffer(cfg.buffer_size, cfg.episode_steps,
                                    {"o": OBS_DIM, "g": GOAL_DIM, "u": ACTION_DIM})
        reward_env = make_env(cfg.task)  # compute_reward only: the task's own metric
        self.reward_fn: RewardFn = reward_env.compute_reward
        if cfg.dropped_fails:
            self.reward_fn = dropped_fail(self.reward_fn)
        self.future_p = 1.0 - 1.0 / (1.0 + cfg.replay_k)
        self.rng = np.random.default_rng([cfg.seed, 11])
        self.epoch = 0
        self.env_steps = 0
        self.wall_s = 0.0
        self.best = -1.0
        self.worker_rng: list[dict[str, Any]] | None = None
        self.run_id = new_run_id(cfg.task, cfg.seed)
        self.legacy_replay: Path | None = None
        self.init_from: dict[str, Any] | None = None
        self.refill_to = 0  # no gradient steps until the buffer holds this many episodes
        if resume and init_from is not None:
            raise ValueError("--init-from starts a run from another one; a resumed run "
                             "continues from its own state")
        if resume:
            self._load_state()
        elif self.run_dir.holds_run():
            raise FileExistsError(
                f"{self.out} already holds a run; pass --resume to continue it "
                "or pick another --out"
            )
        elif init_from is not None:
            self._init_from(Path(init_from))
        if (resume or init_from is not None) and self.buffer.size == 0 and not self.refill_to:
            self.refill_to = min(self.buffer.capacity, REFILL_EPISODES)
            log.warning("trained networks, empty buffer: no gradient steps until it holds "
                        "%d episodes", self.refill_to)

    # ------------------------------------------------------------------- the loop
    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        spec = RolloutSpec(cfg.task, cfg.start, cfg.n_envs, cfg.seed, cfg.episode_steps,
                           cfg.hidden, cfg.layers, cfg.clip_obs, cfg.norm_clip,
                           cfg.noise_eps, cfg.random_eps, cfg.symmetric, perturb=cfg.perturb)
        pool = make_pool(spec, cfg.n_workers, self.backend, self.address)
        bar = _Progress(cfg.total_steps, self.env_steps, self.progress_enabled)
        last_ckpt = time.monotonic()
        stop = StopRequest("finishing this epoch, then saving the training state")
        try:
            if self.worker_rng is not None:
                pool.send("set_rng", self.worker_rng)
                pool.gather()
            while self.env_steps < cfg.total_steps and not stop.requested:
                t0 = time.monotonic()
                row = self._epoch(pool)
                self.wall_s += time.monotonic() - t0
                row.update(epoch=self.epoch, env_steps=self.env_steps, wall_s=round(self.wall_s, 2),
                           steps_per_s=round(cfg.steps_per_epoch / (time.monotonic() - t0), 1))
                self.run_dir.append_progress(row)
                self._maybe_save_best()
                bar.update(cfg.steps_per_epoch, test=f"{row['test_success']:.2f}",
                           sps=f"{row['steps_per_s']:.0f}", best=f"{self.best:.2f}")
                if not self.progress_enabled:
                    log.info("epoch %d steps %d test %.2f (%.0f steps/s)", self.epoch,
                             self.env_steps, row["test_success"], row["steps_per_s"])
                self._maybe_snapshot()
                if time.monotonic() - last_ckpt >= cfg.checkpoint_every_s:
                    self._save_state(pool)
                    last_ckpt = time.monotonic()
            if self.env_steps >= cfg.total_steps:
                self._maybe_snapshot(final=True)
            self._save_state(pool)
            if stop.requested:
                log.info("stopped by signal at %d env steps; state saved, --resume continues",
                         self.env_steps)
        finally:
            stop.restore()
            bar.close()
            pool.close()
        self.run_dir.plot(self._title())
        return {"epoch": self.epoch, "env_steps": self.env_steps, "best_success": self.best,
                "wall_s": self.wall_s}

    def _title(self) -> str:
        return f"{self.cfg.task} (HER+DDPG)"

    def _actor_and_stats(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The actor's weights and a copy of the normaliser stats: the policy as it is now."""
        stats = {k: v.copy() for k, v in self.learner.norm_stats().items()}
        return self.learner.actor_weights(), stats

    def _epoch(self, pool: Pool) -> dict[str, Any]:
        cfg = self.cfg
        closs, aloss, train_succ = [], [], []
        pool.broadcast("rollout", self._actor_and_stats())
        for cycle in range(cfg.n_cycles):
            episodes = pool.gather_episodes()
            self._store(episodes)
            train_succ.append(float(episodes["success"].mean()))
            last = cycle == cfg.n_cycles - 1
            if cfg.overlap and not last:
                pool.broadcast("rollout", self._actor_and_stats())
            if self.buffer.size < self.refill_to:
                continue  # refilling a lost buffer: collect, do not fit
            if self.refill_to:
                log.info("replay buffer refilled (%d episodes): updates resume", self.buffer.size)
                self.refill_to = 0
            batches = (self.buffer.sample(cfg.batch_size, self.rng, self.reward_fn,
                                          self.future_p) for _ in range(cfg.n_batches))
            for c, a in self.learner.update_many(batches):
                closs.append(c)
                aloss.append(a)
            self.learner.update_targets()
            if not cfg.overlap and not last:
                pool.broadcast("rollout", self._actor_and_stats())
        self.epoch += 1
        per = cfg.n_test_episodes // cfg.n_workers
        pool.broadcast("test", (*self._actor_and_stats(), per))
        parts = pool.gather()
        succ = np.concatenate([p["success"] for p in parts])
        err = np.concatenate([p["angle_error"] for p in parts])
        return {"test_success": float(succ.mean()), "test_angle_error": float(err.mean()),
                "train_success": float(np.mean(train_succ)),
                # an epoch spent refilling the buffer has no update and so no loss
                "critic_loss": float(np.mean(closs)) if closs else float("nan"),
                "actor_loss": float(np.mean(aloss)) if aloss else float("nan"),
                "buffer_episodes": self.buffer.size}

    def _store(self, episodes: dict[str, np.ndarray]) -> None:
        """Store episodes and update the normaliser from their HER-relabelled samples."""
        self.buffer.store(episodes)
        self.env_steps += episodes["u"].shape[0] * self.cfg.episode_steps
        n = episodes["u"].shape[0]
        sample = sample_her(episodes, n, n * self.cfg.episode_steps, self.rng,
                            self.reward_fn, self.future_p)
        o, g = network_inputs(sample["o"], sample["g"], self.cfg.clip_obs, self.cfg.symmetric)
        self.learner.o_norm.update(o)
        self.learner.g_norm.update(g)

    # ------------------------------------------------------ what goes into the run dir
    def _manifest(self) -> dict[str, Any]:
        rows = self.run_dir.progress()
        return {
            "name": self.out.name,
            "run_id": self.run_id,
            "preset": preset_name(self.cfg),
            "task": self.cfg.task,
            "axis": self.spec.axis,
            "start": self.cfg.start or self.spec.start,
            "config": self.cfg.to_dict(),
            "env_steps": self.env_steps,
            "epochs": self.epoch,
            "wall_s": round(self.wall_s, 1),
            "curve": {"env_steps": [int(r["env_steps"]) for r in rows],
                      "test_success": [r["test_success"] for r in rows]},
            "versions": versions(),
            "run": self._run_info(),
            "init_from": self.init_from,
            "budget_env_steps": self.budget_env_steps,
        }

    @property
    def budget_env_steps(self) -> int:
        """Env steps this policy's training used in all: its own and its parent's."""
        parent = self.init_from["budget_env_steps"] if self.init_from else 0
        return self.env_steps + int(parent)

    def _maybe_save_best(self) -> None:
        rows = self.run_dir.progress()
        recent = [r["test_success"] for r in rows[-SMOOTH:]]
        score = float(np.mean(recent))
        if score >= self.best:
            self.best = score
            actor, stats = self._actor_and_stats()
            manifest = self._manifest()
            manifest["selection"] = {"smoothed_test_success": score, "epochs_averaged": len(recent),
                                     "episodes_per_epoch": self.cfg.n_test_episodes}
            # keep a previous measured evaluation out: it belonged to other weights
            self.run_dir.save_candidate(actor, stats, manifest)

    def _maybe_snapshot(self, final: bool = False) -> None:
        """Keep the policy at every multiple of ``snapshot_every`` env steps (~0.6 MB each),
        so success against training budget can be measured after the run.

        ``final``: the run has finished, so keep its last policy too, whatever the multiple
        (once). The candidate is chosen on 20-40 noisy test episodes and may be an early
        epoch's; without this a run shorter than ``snapshot_every`` (a fine-tune) leaves its
        end nowhere ``ship --snapshots 1`` can measure it.
        """
        every, epoch = self.cfg.snapshot_every, self.cfg.steps_per_epoch
        if final:
            if not every or self.run_dir.has_snapshot(self.env_steps):
                return
        elif not every or self.env_steps // every == (self.env_steps - epoch) // every:
            return
        actor, stats = self._actor_and_stats()
        self.run_dir.save_snapshot(self.env_steps, actor, stats,
                                   {**self._manifest(), "snapshot": True})

    def _save_state(self, pool: Pool) -> None:
        pool.broadcast("get_rng")
        worker_rng = pool.gather()
        self.run_dir.save_state(self.learner.state_tensors())
        if self.keep_buffer:
            self.run_dir.buffer_store(self.run_id).save(self.buffer.arrays(), self.env_steps)
            if self.legacy_replay is not None:  # moved to the cache: out of the work tree
                self.legacy_replay.unlink(missing_ok=True)
                self.legacy_replay = None
        self.run_dir.save_state_json({
            "run_id": self.run_id,
            "config": self.cfg.to_dict(), "epoch": self.epoch, "env_steps": self.env_steps,
            "wall_s": self.wall_s, "best": self.best, "rng": self.rng.bit_generator.state,
            "worker_rng": worker_rng, "buffer_n_stored": self.buffer.n_stored,
            "init_from": self.init_from, "refill_to": self.refill_to,
            "versions": versions(), "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        })
        self.run_dir.plot(self._title())
        self.run_dir.mark_run(self.run_id, self._run_info())

    def _run_info(self) -> dict[str, Any]:
        return {"env_steps": self.env_steps, "total_steps": self.cfg.total_steps,
                "finished": self.env_steps >= self.cfg.total_steps, "wall_s": round(self.wall_s, 1)}

    def _load_state(self) -> None:
        state = self.run_dir.load_state()
        saved = TrainConfig.from_dict(state["config"])
        for key in ("task", "start", "n_envs", "n_workers", "hidden", "layers", "seed",
                    "symmetric"):
            if getattr(saved, key) != getattr(self.cfg, key):
                raise ValueError(f"--resume: {key} is {getattr(saved, key)!r} in the saved run, "
                                 f"{getattr(self.cfg, key)!r} now; they must match")
        self.learner.load_state_tensors(self.run_dir.load_state_tensors())
        self.epoch, self.env_steps = int(state["epoch"]), int(state["env_steps"])
        self.wall_s, self.best = float(state["wall_s"]), float(state["best"])
        self.rng.bit_generator.state = state["rng"]
        self.worker_rng = state["worker_rng"]
        self.init_from = state.get("init_from")
        self.refill_to = int(state.get("refill_to", 0))  # stopped mid-refill: refill on
        self._load_buffer(state)
        self.run_dir.truncate_progress(self.epoch)

    def _init_from(self, parent: Path) -> None:
        """Start from the learner ``parent``'s run saved last, with this run's own config.

        The networks' shapes must match; everything else (task, start, updates, exploration)
        may differ, which is the point: same skill, another start distribution, or another
        learning rate. A parent of the same task also lends its replay buffer, where this
        machine's cache holds it at the parent's last save: its episodes are this task's
        experience, and a cold buffer would spend the first epochs refitting the critic to a
        few new episodes. Another task's episodes come from another start distribution, so
        that child starts empty.
        """
        src = RunDir(parent, self.run_dir.buffer_root)
        try:
            state = src.load_state()
        except FileNotFoundError:
            raise FileNotFoundError(f"--init-from: {parent} holds no training state "
                                    f"({src.state_dir / STATE_JSON} is missing)") from None
        saved = TrainConfig.from_dict(state["config"])
        for key in ("hidden", "layers"):
            if getattr(saved, key) != getattr(self.cfg, key):
                raise ValueError(f"--init-from: {key} is {getattr(saved, key)!r} in {parent}, "
                                 f"{getattr(self.cfg, key)!r} here; the networks must match")
        self.learner.load_state_tensors(src.load_state_tensors())
        parent_init = state.get("init_from") or {}
        # the parent's path may not outlive it (a run replaced by its child lives on in git
        # only), so its state's hash names it wherever it ends up
        self.init_from = {
            "path": _portable(parent), "run_id": state.get("run_id"), "task": saved.task,
            "state_sha256": sha256_file(src.state_dir / STATE_TENSORS),
            "symmetric": saved.symmetric, "env_steps": int(state["env_steps"]),
            "budget_env_steps": int(state["env_steps"])
            + int(parent_init.get("budget_env_steps", 0)),
            "buffer_episodes": self._parent_buffer(src, state) if saved.task == self.cfg.task
            else 0,
            # another task's snapshots are another skill: they are not this run's history
            "lineage_snapshots": self.run_dir.inherit_snapshots(src)
            if saved.task == self.cfg.task else 0,
        }
        log.info("starting from %s (%s, %d env steps): its networks, optimisers and "
                 "normaliser, %d of its episodes", parent, saved.task,
                 self.init_from["env_steps"], self.init_from["buffer_episodes"])

    def _parent_buffer(self, src: RunDir, state: dict[str, Any]) -> int:
        """Load the parent run's saved buffer if it matches its state; episodes loaded."""
        found: dict[str, np.ndarray] | BufferMismatch = BufferMismatch(
            "the parent's state names no run id")
        if "run_id" in state:
            found = src.buffer_store(str(state["run_id"])).load(
                int(state["env_steps"]), int(state["buffer_n_stored"]))
        return self._take_buffer(found, "--init-from starts with an empty replay buffer")

    def _load_buffer(self, state: dict[str, Any]) -> None:
        """The saved episodes if they belong to this run at this step, else an empty buffer.

        A buffer of another ``buffer_size`` is carried over (the newest episodes that fit);
        a state saved before run ids existed finds its buffer beside it, once.
        """
        n_stored = int(state["buffer_n_stored"])
        found: dict[str, np.ndarray] | BufferMismatch
        if "run_id" in state:
            self.run_id = str(state["run_id"])
            found = self.run_dir.buffer_store(self.run_id).load(self.env_steps, n_stored)
        else:
            found = self.run_dir.load_legacy_buffer(n_stored)
            if self.run_dir.legacy_replay.is_file():
                self.legacy_replay = self.run_dir.legacy_replay
        self._take_buffer(found, "resuming with an EMPTY replay buffer (the networks, "
                                 "optimisers and normaliser are restored)")

    def _take_buffer(self, found: dict[str, np.ndarray] | BufferMismatch,
                     if_empty: str) -> int:
        """Fill the buffer with ``found``, or log why it stays empty; the episodes it holds."""
        if isinstance(found, BufferMismatch):
            log.warning("%s: %s", found.reason, if_empty)
            return 0
        self.buffer.load_arrays(found)
        if self.buffer.capacity != int(found.get("capacity", [self.buffer.capacity])[0]):
            log.warning("buffer size changed: kept the newest %d of %d saved episodes",
                        self.buffer.size, found["o"].shape[0])
        log.info("replay buffer restored: %d episodes", self.buffer.size)
        return self.buffer.size


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False,
          progress: bool = True, backend: str = "local",
          address: str | None = None, init_from: str | Path | None = None) -> dict[str, Any]:
    """Run (or with ``resume`` continue) a training run into ``out_dir``; its summary."""
    return Trainer(cfg, out_dir, resume=resume, progress=progress, backend=backend,
                   address=address, init_from=init_from).run()

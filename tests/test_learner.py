"""The learner's speed options change how an update is computed, not what it computes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.her.config import TrainConfig
from trainer.her.ddpg import DDPGLearner, synthetic_batch


def _step(**over) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], float]:
    learner = DDPGLearner(TrainConfig(hidden=64, **over))
    before = {k: v.clone() for k, v in learner.critic.state_dict().items()}
    losses = [learner.update(synthetic_batch(256, seed=i))[0] for i in range(3)]
    return before, learner.critic.state_dict(), losses[-1]


@pytest.mark.parametrize("adam", ["foreach", "fused"])
def test_adam_kernels_take_the_same_step(adam):
    _, ref, ref_loss = _step(adam="single")
    _, got, loss = _step(adam=adam)
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-5, atol=1e-6)
    assert loss == pytest.approx(ref_loss, rel=1e-5)


def test_bf16_update_moves_the_weights_like_fp32():
    before, ref, ref_loss = _step()
    _, got, loss = _step(bf16=True)
    assert np.isfinite(loss) and loss == pytest.approx(ref_loss, rel=0.05)
    for k in ref:
        d_ref = (ref[k] - before[k]).flatten()
        d_got = (got[k] - before[k]).flatten()
        cos = torch.nn.functional.cosine_similarity(d_ref, d_got, dim=0)
        assert cos > 0.9, (k, float(cos))
        assert got[k].dtype == torch.float32  # the weights stay fp32 under autocast


def _cycle(learner_threads: int, n: int = 5) -> tuple[DDPGLearner, list[tuple[float, float]]]:
    learner = DDPGLearner(TrainConfig(hidden=64, adam="fused", learner_threads=learner_threads))
    batches = (synthetic_batch(512, seed=i) for i in range(n))  # drawn lazily, as in training
    return learner, learner.update_many(batches)


def test_pipelined_actor_steps_compute_exactly_the_sequential_updates():
    """The actor's step k beside the critic's step k+1: every weight, moment and loss the same
    bit for bit as critic k, actor k, critic k+1, ... on one thread."""
    ref, ref_losses = _cycle(1)
    got, losses = _cycle(2)
    assert losses == ref_losses
    ref_state, got_state = ref.state_tensors(), got.state_tensors()
    assert ref_state.keys() == got_state.keys()
    for k in ref_state:
        assert torch.equal(got_state[k], ref_state[k]), k
    # and the pipelined cycle did move both networks (a test that could fail)
    fresh = DDPGLearner(TrainConfig(hidden=64, adam="fused")).state_tensors()
    assert not torch.equal(fresh["actor.net.0.weight"], got_state["actor.net.0.weight"])
    assert not torch.equal(fresh["critic.net.0.weight"], got_state["critic.net.0.weight"])


def test_update_is_one_step_of_update_many():
    one = DDPGLearner(TrainConfig(hidden=64))
    many = DDPGLearner(TrainConfig(hidden=64))
    batch = synthetic_batch(256, seed=3)
    assert one.update(batch) == many.update_many([batch])[0]


def test_learner_threads_beyond_two_are_refused():
    with pytest.raises(ValueError, match="learner_threads must be 1 or 2"):
        TrainConfig(learner_threads=3)


def test_unknown_adam_is_refused():
    with pytest.raises(ValueError, match="adam must be one of"):
        TrainConfig(adam="lion")



# --------------------------------------------------------------------------- one update by hand
Weights = dict[str, np.ndarray]


def _forward(net: Weights, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A one-hidden-layer ReLU MLP (``net.0``, ``net.2``): its output and hidden pre-activation."""
    pre = inputs @ net["net.0.weight"].T + net["net.0.bias"]
    return np.maximum(pre, 0.0) @ net["net.2.weight"].T + net["net.2.bias"], pre


def _backward(net: Weights, inputs: np.ndarray, pre: np.ndarray, d_out: np.ndarray
              ) -> tuple[Weights, np.ndarray]:
    """Gradients of sum(d_out * output): by every weight, and by the inputs."""
    d_pre = (d_out @ net["net.2.weight"]) * (pre > 0)
    grads = {"net.0.weight": d_pre.T @ inputs, "net.0.bias": d_pre.sum(0),
             "net.2.weight": d_out.T @ np.maximum(pre, 0.0), "net.2.bias": d_out.sum(0)}
    return grads, d_pre @ net["net.0.weight"]


def _adam_first_step(p: np.ndarray, g: np.ndarray, lr: float, eps: float = 1e-8) -> np.ndarray:
    """Adam's first step from zero moments: the bias corrections cancel (1 - beta) exactly."""
    return p - lr * g / (np.abs(g) + eps)


def test_one_update_is_the_hand_computed_ddpg_step():
    """Critic then actor on a 1-hidden-layer net of width 3, in float64 numpy, against
    ``DDPGLearner.update`` (float32 torch): targets from the target nets, clipped to
    [-1/(1-gamma), 0]; the critic's squared error; the actor's -Q + l2 pi^2 through the
    critic as just updated; one Adam step each; then the polyak move of the targets."""
    cfg = TrainConfig(hidden=3, layers=1, adam="single")
    learner = DDPGLearner(cfg)
    batch = synthetic_batch(5, seed=3)
    batch["r"][:] = np.array([0.0, -1.0, -1.0, 0.0, -1.0], np.float32)

    def weights(net: torch.nn.Module) -> Weights:
        return {k: v.detach().numpy().astype(np.float64) for k, v in net.state_dict().items()}

    actor, critic = weights(learner.actor), weights(learner.critic)
    # a fresh normaliser (mean 0, std 1): the inputs are o and g clipped to +-norm_clip
    x, x2 = (np.clip(np.concatenate([batch[o], batch["g"]], 1).astype(np.float64), -5.0, 5.0)
             for o in ("o", "o2"))
    u, r, n = batch["u"].astype(np.float64), batch["r"].astype(np.float64), len(batch["r"])

    def pi(net: Weights, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out, pre = _forward(net, inputs)
        return np.tanh(out), pre

    def q(net: Weights, inputs: np.ndarray, action: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xu = np.concatenate([inputs, action], 1)
        out, pre = _forward(net, xu)
        return out[:, 0], pre, xu

    gamma = 1.0 - 1.0 / cfg.episode_steps
    q2, _, _ = q(critic, x2, pi(actor, x2)[0])  # the targets are still the nets' copies
    y = np.clip(r + gamma * q2, -1.0 / (1.0 - gamma), 0.0)
    q1, pre_c, xu = q(critic, x, u)
    critic_loss = np.mean((q1 - y) ** 2)
    g_critic, _ = _backward(critic, xu, pre_c, (2.0 * (q1 - y) / n)[:, None])
    critic_new = {k: _adam_first_step(v, g_critic[k], cfg.lr_critic) for k, v in critic.items()}

    action, pre_a = pi(actor, x)
    q_pi, pre_q, xu_pi = q(critic_new, x, action)
    actor_loss = -np.mean(q_pi) + cfg.action_l2 * np.mean(action ** 2)
    _, d_xu = _backward(critic_new, xu_pi, pre_q, np.full((n, 1), -1.0 / n))
    d_action = d_xu[:, x.shape[1]:] + cfg.action_l2 * 2.0 * action / action.size
    g_actor, _ = _backward(actor, x, pre_a, d_action * (1.0 - action ** 2))  # through tanh
    actor_new = {k: _adam_first_step(v, g_actor[k], cfg.lr_actor) for k, v in actor.items()}

    got_critic_loss, got_actor_loss = learner.update(batch)
    assert got_critic_loss == pytest.approx(critic_loss, rel=1e-5)
    assert got_actor_loss == pytest.approx(actor_loss, rel=1e-5)
    for name, before, want in (("critic", critic, critic_new), ("actor", actor, actor_new)):
        got = weights(getattr(learner, name))
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=0, atol=2e-6, err_msg=f"{name} {k}")
        assert np.abs(got["net.2.weight"] - before["net.2.weight"]).max() == pytest.approx(
            cfg.lr_actor, rel=1e-2)  # Adam's first step moves a weight by about lr

    learner.update_targets()
    for name, before, after in (("critic", critic, critic_new), ("actor", actor, actor_new)):
        target = weights(getattr(learner, f"{name}_target"))
        for k in before:
            np.testing.assert_allclose(target[k], cfg.polyak * before[k]
                                       + (1 - cfg.polyak) * after[k],
                                       rtol=0, atol=1e-6, err_msg=f"{name}_target {k}")


def test_native_bf16_reads_the_cpu_flags_and_the_trainer_warns_without_them(tmp_path, caplog,
                                                                            monkeypatch):
    import logging

    import trainer.her.train as train_mod
    from trainer.her.ddpg import native_bf16

    amd = tmp_path / "avx2"
    amd.write_text("processor\t: 0\nflags\t\t: fpu sse avx avx2 fma\n\nprocessor\t: 1\n")
    amx = tmp_path / "amx"
    amx.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16\n")
    (tmp_path / "none").write_text("processor\t: 0\n")
    assert native_bf16(amd) is False and native_bf16(amx) is True
    assert native_bf16(tmp_path / "none") is None
    assert native_bf16(tmp_path / "missing") is None
    caplog.set_level(logging.WARNING, logger="trainer")
    cfg = TrainConfig(hidden=32, n_cycles=1, n_batches=1, batch_size=32, bf16=True)
    monkeypatch.setattr(train_mod, "native_bf16", lambda: native_bf16(amd))
    train_mod.Trainer(cfg, tmp_path / "run", progress=False)
    assert "no native bfloat16" in caplog.text and "--no-bf16" in caplog.text
    caplog.clear()
    monkeypatch.setattr(train_mod, "native_bf16", lambda: native_bf16(amx))
    train_mod.Trainer(cfg, tmp_path / "run2", progress=False)
    assert "no native bfloat16" not in caplog.text

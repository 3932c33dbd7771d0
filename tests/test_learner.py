"""The learner's speed options change how an update is computed, not what it computes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.config import TrainConfig
from trainer.ddpg import DDPGLearner, synthetic_batch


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


def test_unknown_adam_is_refused():
    with pytest.raises(ValueError, match="adam must be one of"):
        TrainConfig(adam="lion")

"""Checkpoints: round trip, tampering refused, shapes checked, no pickle anywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trainer.policy import CheckpointError, Policy, save_untrained


def test_round_trip_and_batch(tmp_path):
    manifest = save_untrained(tmp_path / "m", "rotate-z", hidden=32, seed=3)
    policy = Policy.load(tmp_path / "m")
    assert policy.sha256 == manifest["sha256"] and policy.axis == "z"
    rng = np.random.default_rng(0)
    o, g = rng.normal(size=(5, 61)), rng.normal(size=(5, 7))
    batch = policy.act(o, g)
    assert batch.shape == (5, 20) and np.all(np.abs(batch) <= 1)
    single = np.stack([policy.act(o[i], g[i]) for i in range(5)])
    assert np.array_equal(batch, single)  # fixed inference blocks: batch-invariant bits
    again = Policy.load(tmp_path / "m").act(o, g)
    assert np.array_equal(batch, again)
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert m["versions"]["mujoco"] == "3.11.0" and m["versions"]["torch"].startswith("2.13.0")


def test_tampered_weights_are_refused(tmp_path):
    save_untrained(tmp_path / "m", "rotate-z", hidden=32)
    path = tmp_path / "m" / "policy.safetensors"
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        Policy.load(tmp_path / "m")


def test_shape_mismatch_is_refused(tmp_path):
    save_untrained(tmp_path / "m", "rotate-z", hidden=32)
    mpath = tmp_path / "m" / "manifest.json"
    m = json.loads(mpath.read_text())
    m["config"]["hidden"] = 64
    mpath.write_text(json.dumps(m))
    with pytest.raises(CheckpointError, match="network"):
        Policy.load(tmp_path / "m")


def test_missing_and_bad_inputs(tmp_path):
    with pytest.raises(CheckpointError, match="manifest"):
        Policy.load(tmp_path)
    save_untrained(tmp_path / "m", "rotate-x", hidden=32)
    policy = Policy.load(tmp_path / "m")
    with pytest.raises(ValueError, match="observation"):
        policy.act(np.zeros(60), np.zeros(7))


@pytest.mark.parametrize(("key", "value", "words"), [
    ("hidden", 2**31, "config.hidden"),     # would be a 584 GB first layer
    ("layers", 10**12, "config.layers"),    # would be 10**12 modules
    ("hidden", 0, "positive integer"),
    ("layers", True, "positive integer"),
])
def test_manifest_config_is_checked_against_the_header_before_any_network_is_built(
        tmp_path, monkeypatch, key, value, words):
    import trainer.policy as checkpoint

    save_untrained(tmp_path / "m", "rotate-z", hidden=16)
    mpath = tmp_path / "m" / "manifest.json"
    m = json.loads(mpath.read_text())
    m["config"][key] = value  # weights, sha256 and shapes untouched: only the config lies
    mpath.write_text(json.dumps(m))
    built = []

    class Spy(checkpoint.Actor):
        def __init__(self, *args, **kwargs):
            built.append((args, kwargs))
            raise AssertionError(f"a network of {args} was built before the shapes were checked")

    monkeypatch.setattr(checkpoint, "Actor", Spy)
    with pytest.raises(CheckpointError, match=words):
        Policy.load(tmp_path / "m")
    assert built == []


def test_header_shapes_are_read_without_the_tensors(tmp_path):
    from trainer.policy import header_shapes

    manifest = save_untrained(tmp_path / "m", "rotate-x", hidden=24, layers=3)
    shapes = header_shapes(tmp_path / "m" / "policy.safetensors")
    assert shapes == {k: tuple(v) for k, v in manifest["shapes"].items()}
    assert shapes["actor.net.0.weight"] == (24, 68) and shapes["actor.net.6.bias"] == (20,)

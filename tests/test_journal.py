"""The evaluation journal: what a row's digest covers, and a torn file still reads."""

from __future__ import annotations

import logging

import numpy as np

from trainer.chain.request import EpisodeRequest
from trainer.evaluation import journal
from trainer.evaluation.journal import Journal, episode_modules, job_digest


def test_the_episode_code_is_the_planner_and_policy_not_the_learner():
    names = set(episode_modules())
    assert {"trainer", "trainer.chain.planner", "trainer.chain.executor", "trainer.policy",
            "trainer.hand.env", "trainer.her.networks", "trainer.rotation.decompose"} <= names
    assert "trainer.her.train" not in names and "trainer.her.ddpg" not in names
    assert not any(n.startswith("trainer.evaluation") for n in names)


def test_a_digest_changes_with_what_decides_the_episode_and_nothing_else(monkeypatch):
    rotation = (np.cos(0.4), 0.0, 0.0, np.sin(0.4))
    base = EpisodeRequest(rotation=rotation, seed=7, sequence="zyz", record="summary")
    d = job_digest(base, "xyz-zyz-1-0000", ["b", "a"])
    same = EpisodeRequest(rotation=tuple(np.asarray(rotation)), seed=7, sequence="zyz",
                          record="summary")
    assert job_digest(same, "xyz-zyz-1-0000", ["a", "b"]) == d  # arrays, order of hashes
    others = [job_digest(EpisodeRequest(rotation=rotation, seed=8, sequence="zyz",
                                        record="summary"), "xyz-zyz-1-0000", ["a", "b"]),
              job_digest(EpisodeRequest(rotation=rotation, seed=7, sequence="zyz",
                                        record="summary", mode="converge"),
                         "xyz-zyz-1-0000", ["a", "b"]),
              job_digest(base, "xyz-zyz-1-0001", ["a", "b"]),
              job_digest(base, "xyz-zyz-1-0000", ["a", "c"])]
    assert len({d, *others}) == 5
    monkeypatch.setattr(journal, "episode_code_digest", lambda: "edited planner")
    assert job_digest(base, "xyz-zyz-1-0000", ["a", "b"]) != d


def test_rows_survive_a_torn_last_line_and_later_rows_win(tmp_path, caplog):
    store = Journal(tmp_path / "sub" / "j.jsonl")
    assert store.load() == {}
    store.append([{"digest": "a", "success": False}, {"digest": "b", "success": True}])
    store.append([{"digest": "a", "success": True}])
    with store.path.open("a") as f:
        f.write('{"digest": "c", "succ')  # killed mid-write
    with caplog.at_level(logging.WARNING):
        rows = store.load([{"digest": "d", "success": True}, {"no": "digest"}])
    assert sorted(rows) == ["a", "b", "d"] and rows["a"]["success"] is True
    assert "skipped 1 unreadable line" in caplog.text
    assert Journal(None).load() == {} and Journal(None).append([{"digest": "x"}]) is None
    (tmp_path / "bad.gz").write_text("not gzip")
    assert journal.read_rows(tmp_path / "bad.gz") == []
    assert journal.read_rows(tmp_path / "absent.gz") == []
    rows = [{"digest": "e", "angle_error": 0.1 + 0.2}, {"digest": "f"}]
    journal.write_rows(tmp_path / "a.gz", rows)
    journal.write_rows(tmp_path / "b.gz", rows)
    assert journal.read_rows(tmp_path / "a.gz") == rows  # floats exact
    assert (tmp_path / "a.gz").read_bytes() == (tmp_path / "b.gz").read_bytes()


def test_another_kind_of_cpu_is_another_digest(monkeypatch):
    """Episodes part between AVX-512 and AVX2 machines, so their rows must not mix."""
    here = journal.cpu_platform()
    assert here["simd"] and here["machine"] and here["vendor"]
    before = journal.episode_code_digest()
    journal.episode_code_digest.cache_clear()
    monkeypatch.setattr(journal, "cpu_platform", lambda: {**here, "simd": "another"})
    try:
        assert journal.episode_code_digest() != before
    finally:
        journal.episode_code_digest.cache_clear()


def test_the_code_digest_ignores_docstrings_comments_and_wrapping_but_not_code():
    base = 'def f(x):\n    """Why."""\n    return x + 1  # one\n\n\nLIMIT = 3\n"""The limit."""\n'
    reworded = ('def f(x):\n    """Why, said\n    otherwise."""\n    return (x\n'
                '            + 1)\nLIMIT = 3\n"""Another word."""\n')
    assert journal.code_form(base) == journal.code_form(reworded)
    assert journal.code_form(base) != journal.code_form(base.replace("x + 1", "x + 2"))
    assert journal.code_form(base) != journal.code_form(base.replace("LIMIT = 3", "LIMIT = 4"))
    assert journal.code_form('s = "text"\n') != journal.code_form('s = "other"\n')

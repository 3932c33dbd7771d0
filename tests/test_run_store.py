"""The run store: pack a run into one checked tarball, unpack it safely elsewhere."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pytest

from trainer import run_store
from trainer.cli import main
from trainer.her.run_dir import CANDIDATE, RESUME, SNAPSHOTS, RunDir
from trainer.run_store import PACK_INFO, PackError, pack, runs_root, unpack


def make_run(root: Path) -> Path:
    run = root / "models" / "rotate-q"
    for rel, data in {
        "progress.csv": b"epoch,env_steps\n1,100\n",
        "manifest.json": b"{}\n",
        f"{CANDIDATE}/policy.safetensors": b"\x00weights" * 100,
        f"{SNAPSHOTS}/000000100/manifest.json": b'{"env_steps": 100}\n',
        f"{RESUME}/state.json": b'{"run_id": "r"}\n',
        "budget_curves.journal.jsonl": b'{"case_id": 1}\n',
        "seed-1/progress.csv": b"another run\n",     # a nested run: not this run's
        f"{CANDIDATE}/.policy.abc": b"half written",  # caught mid-write
        f"{RESUME}/state.safetensors.tmp": b"half written",
    }.items():
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_bytes(data)
    (run / "link").symlink_to(root)
    return run


def test_the_store_is_configurable_and_outside_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("DAVENPORT_RUNS", str(tmp_path / "store"))
    assert runs_root() == tmp_path / "store"
    monkeypatch.delenv("DAVENPORT_RUNS")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert runs_root() == tmp_path / "data" / "davenport-hrl" / "runs"
    monkeypatch.delenv("XDG_DATA_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert runs_root() == tmp_path / ".local" / "share" / "davenport-hrl" / "runs"


def test_run_markers_are_the_run_directorys_files(tmp_path):
    d = RunDir(tmp_path)
    assert set(run_store.RUN_MARKERS) == {d.progress_csv.name, d.state_dir.name}


def test_pack_and_unpack_give_the_run_back_byte_for_byte(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DAVENPORT_RUNS", str(tmp_path / "store"))
    run = make_run(tmp_path)
    done = pack(Path("models/rotate-q"))
    assert done.tarball.parent == tmp_path / "store"
    assert done.tarball.name.startswith("models-rotate-q-")
    assert done.sha256 == hashlib.sha256(done.tarball.read_bytes()).hexdigest()
    assert (done.tarball.parent / (done.tarball.name + ".sha256")).read_text() == \
        f"{done.sha256}  {done.tarball.name}\n"
    assert done.files == 6
    assert any("seed-1" in x for x in done.left_out) and any("link" in x for x in done.left_out)

    got = unpack(done.tarball, tmp_path / "elsewhere")
    want = {p.relative_to(run).as_posix(): p.read_bytes() for p in run.rglob("*")
            if p.is_file() and not p.is_symlink() and "seed-1" not in p.parts
            and not p.name.startswith(".policy.") and not p.name.endswith(".tmp")}
    have = {p.relative_to(got.into).as_posix(): p.read_bytes()
            for p in got.into.rglob("*") if p.is_file()}
    assert have == want and sorted(got.written) == sorted(want)
    # the same files give the same tarball
    again = pack(run, tmp_path / "again.tar.gz")
    assert again.sha256 == done.sha256
    # unpacking over itself changes nothing; by default it goes where the pack came from
    (tmp_path / "models" / "rotate-q" / "manifest.json").unlink()
    back = unpack(done.tarball)
    assert back.into == Path("models/rotate-q") and back.written == ["manifest.json"]
    assert len(back.unchanged) == 5


def test_unpack_refuses_a_changed_tarball_and_clobbers_nothing(tmp_path):
    run = make_run(tmp_path)
    done = pack(run, tmp_path / "p.tar.gz")
    with pytest.raises(PackError, match="sha256"):
        unpack(done.tarball, tmp_path / "x", sha256="0" * 64)
    (tmp_path / "y" / CANDIDATE).mkdir(parents=True)
    mine = tmp_path / "y" / "manifest.json"
    mine.write_bytes(b"my own\n")
    with pytest.raises(FileExistsError, match="nothing was written"):
        unpack(done.tarball, tmp_path / "y")
    assert mine.read_bytes() == b"my own\n"
    assert not list((tmp_path / "y" / CANDIDATE).iterdir())
    unpack(done.tarball, tmp_path / "y", overwrite=True)
    assert mine.read_bytes() == b"{}\n"


def evil_pack(path: Path, members: list[tarfile.TarInfo], listed: list[str] | None = None
              ) -> Path:
    """A tarball that passes the hash check (its .sha256 is right) but holds ``members``."""
    info = {"format": 1, "run": "r", "files": {n: hashlib.sha256(b"x").hexdigest()
                                               for n in (listed or [])}}
    with tarfile.open(path, "w:gz") as tar:
        doc = json.dumps(info).encode()
        head = tarfile.TarInfo(PACK_INFO)
        head.size = len(doc)
        tar.addfile(head, io.BytesIO(doc))
        for m in members:
            tar.addfile(m, io.BytesIO(b"x") if m.isreg() else None)
    path.with_name(path.name + ".sha256").write_text(
        hashlib.sha256(path.read_bytes()).hexdigest() + "  " + path.name + "\n")
    return path


def _file(name: str) -> tarfile.TarInfo:
    m = tarfile.TarInfo(name)
    m.size = 1
    return m


def _link(name: str, kind: bytes, target: str) -> tarfile.TarInfo:
    m = tarfile.TarInfo(name)
    m.type, m.linkname = kind, target
    return m


@pytest.mark.parametrize(("member", "words"), [
    (_file("/etc/evil"), "absolute"),
    (_file("../evil"), r"'\.\.'"),
    (_file("a/../../evil"), r"'\.\.'"),
    (_link("evil", tarfile.SYMTYPE, "/etc/passwd"), "a link"),
    (_link("evil", tarfile.LNKTYPE, "/etc/passwd"), "a link"),
    (_link("d", tarfile.DIRTYPE, ""), "a directory"),
    (_link("dev", tarfile.CHRTYPE, ""), "not a plain file"),
])
def test_unpack_refuses_unsafe_members(tmp_path, member, words):
    tarball = evil_pack(tmp_path / "evil.tar.gz", [member], [member.name])
    with pytest.raises(PackError, match=words):
        unpack(tarball, tmp_path / "into")
    assert not (tmp_path / "into").exists() or not any((tmp_path / "into").rglob("*"))
    assert not (tmp_path.parent / "evil").exists()


def test_unpack_refuses_members_its_list_does_not_name(tmp_path):
    tarball = evil_pack(tmp_path / "e.tar.gz", [_file("extra")], [])
    with pytest.raises(PackError, match="not listed"):
        unpack(tarball, tmp_path / "into")
    tarball = evil_pack(tmp_path / "m.tar.gz", [], ["missing"])
    with pytest.raises(PackError, match="lacks"):
        unpack(tarball, tmp_path / "into")


def test_unpack_does_not_follow_a_link_out_of_the_target(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (tmp_path / "into").mkdir()
    (tmp_path / "into" / "sub").symlink_to(outside, target_is_directory=True)
    tarball = evil_pack(tmp_path / "l.tar.gz", [_file("sub/f")], ["sub/f"])
    with pytest.raises(PackError, match="outside"):
        unpack(tarball, tmp_path / "into")
    assert not list(outside.iterdir())


def test_pack_and_unpack_commands(tmp_path, capsys):
    run = make_run(tmp_path)
    assert main(["pack", "--run", str(run), "--out", str(tmp_path / "p.tar.gz")]) == 0
    assert "packed 6 files" in capsys.readouterr().out
    assert main(["pack", "--run", str(run), "--out", str(tmp_path / "p.tar.gz")]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["unpack", str(tmp_path / "p.tar.gz"), "--into", str(tmp_path / "u")]) == 0
    assert "unpacked 6 files" in capsys.readouterr().out
    (tmp_path / "p.tar.gz.sha256").unlink()
    assert main(["unpack", str(tmp_path / "p.tar.gz"), "--into", str(tmp_path / "v")]) == 2
    assert "--sha256" in capsys.readouterr().err

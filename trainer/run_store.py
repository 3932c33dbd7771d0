"""The run store: a run's artefacts outside git, packed into one checked tarball.

Git keeps what the service serves and what the results quote; the rest of a run (the
snapshots a budget curve does not need, the ``lineage/`` copies, the ``candidate/``,
evaluation journals) is ignored by git (``.gitignore``) and handed over as one file:

    python -m trainer pack --run models/rotate-z           # -> <store>/models-rotate-z-<UTC>.tar.gz
    python -m trainer unpack <store>/models-rotate-z-....tar.gz --into models/rotate-z

The store is ``$DAVENPORT_RUNS``, else ``$XDG_DATA_HOME/davenport-hrl/runs``, else
``~/.local/share/davenport-hrl/runs``: user data, not the cache (the replay buffers'
``$DAVENPORT_CACHE``), since a pack may be the only copy of a run's history.

A pack holds every regular file under the run directory except temporary ones, and not
the runs nested in it (a subdirectory with its own ``progress.csv`` or ``resume/``, e.g.
``models/rotate-z/seed-0``: pack each on its own). It holds no replay buffer: that stays
in the cache, and a run resumed elsewhere starts with an empty one (``buffer_store``).
Its first member, ``PACK_INFO``, names the run and the sha256 of every file; beside the
tarball, ``<tarball>.sha256`` holds its own hash in ``sha256sum`` form. The tarball is
reproducible: members sorted, owners and the gzip stamp blanked, so the same files give
the same hash.

``unpack`` checks the tarball's hash first, then accepts only plain files at relative
paths that stay inside the target (no absolute path, no ``..``, no link or device), each
written through a temp file and its hash checked before it replaces anything. A file
already there with the same bytes is left alone; one with other bytes stops the unpack
before anything is written, unless ``overwrite``.

Standard library only (with ``trainer.files``): packing needs neither torch nor MuJoCo.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import os
import tarfile
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any

from trainer.files import sha256_file

RUNS_ENV = "DAVENPORT_RUNS"
PACK_INFO = "davenport-pack.json"
PACK_FORMAT = 1
RUN_MARKERS = ("progress.csv", "resume")
"""What makes a directory a run (``trainer.her.run_dir``'s ``progress.csv`` and ``resume/``):
a nested one is another run and is not packed with its parent."""
TEMPORARY = (".policy.", ".tmp")
"""Names of files caught mid-write (``checkpoint.save_policy``'s ``.policy.*``, ``*.tmp``)."""


class PackError(ValueError):
    """A pack that cannot be made, or a tarball that is not a safe, intact pack."""


def runs_root() -> Path:
    """Where packs go by default: ``$DAVENPORT_RUNS``, else the user's data directory."""
    if os.environ.get(RUNS_ENV):
        return Path(os.environ[RUNS_ENV])
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "davenport-hrl" / "runs"


def is_run(path: Path) -> bool:
    return any((path / marker).exists() for marker in RUN_MARKERS)


@dataclass
class Contents:
    """The files a pack of ``run`` holds (relative POSIX paths) and what it leaves out."""

    run: Path
    files: list[str] = field(default_factory=list)
    nested_runs: list[str] = field(default_factory=list)
    links: list[str] = field(default_factory=list)


def contents(run: Path) -> Contents:
    """Every regular file under ``run`` but temporary ones, links and nested runs'."""
    out = Contents(run)

    def walk(d: Path) -> None:
        for p in sorted(d.iterdir()):
            rel = p.relative_to(run).as_posix()
            if p.is_symlink():
                out.links.append(rel)
            elif p.is_dir():
                if is_run(p):
                    out.nested_runs.append(rel)
                else:
                    walk(p)
            elif p.is_file() and not (p.name.startswith(TEMPORARY[0])
                                      or p.name.endswith(TEMPORARY[1])):
                out.files.append(rel)

    walk(run)
    return out


def _slug(run: Path) -> str:
    try:
        rel = run.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        rel = Path(run.resolve().name)
    return "-".join(rel.parts) or "run"


def _recorded_run(run: Path) -> str:
    """The run's path as the pack records it: relative to here when it is below here."""
    try:
        return run.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return run.resolve().name


def _member(name: str, size: int, mtime: float) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, int(mtime), 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


@dataclass(frozen=True)
class Packed:
    tarball: Path
    sha256: str
    files: int
    bytes: int
    left_out: list[str]


def pack(run: str | Path, out: str | Path | None = None) -> Packed:
    """Pack ``run``'s files into ``out`` (default: the store) and write ``out.sha256``."""
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run directory")
    found = contents(run)
    if not found.files:
        raise PackError(f"{run}: no files to pack")
    if out is None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        out = runs_root() / f"{_slug(run)}-{stamp}.tar.gz"
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: give another --out")
    hashes = {rel: sha256_file(run / rel) for rel in found.files}
    size = sum((run / rel).stat().st_size for rel in found.files)
    info: dict[str, Any] = {"format": PACK_FORMAT, "run": _recorded_run(run), "files": hashes,
                            "bytes": size}
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as raw, \
                gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz, \
                tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
            doc = (json.dumps(info, indent=2, sort_keys=True) + "\n").encode()
            tar.addfile(_member(PACK_INFO, len(doc), 0), io.BytesIO(doc))
            for rel in found.files:
                st = (run / rel).stat()
                with (run / rel).open("rb") as f:
                    tar.addfile(_member(rel, st.st_size, st.st_mtime), f)
        os.chmod(tmp, 0o644)
        digest = sha256_file(tmp)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    sha_file(out).write_text(f"{digest}  {out.name}\n")
    left = [f"{p}/ (another run: pack it on its own)" for p in found.nested_runs]
    left += [f"{p} (a link)" for p in found.links]
    return Packed(out, digest, len(found.files), size, left)


def sha_file(tarball: Path) -> Path:
    return tarball.with_name(tarball.name + ".sha256")


def safe_member_path(name: str) -> PurePosixPath:
    """``name`` as a relative path that stays inside the target, or ``PackError``."""
    path = PurePosixPath(name)
    if not name or "\\" in name or "\0" in name:
        raise PackError(f"member {name!r}: not a plain relative path")
    if path.is_absolute() or name.startswith("/"):
        raise PackError(f"member {name!r}: absolute path")
    if any(part in ("..", "") for part in name.split("/")) or path.parts[:1] == (".",):
        raise PackError(f"member {name!r}: a path with '..', '.' or an empty part")
    return path


def _members(tar: tarfile.TarFile) -> Iterator[tuple[tarfile.TarInfo, PurePosixPath]]:
    for member in tar:
        path = safe_member_path(member.name)
        if not member.isreg():
            kind = ("a link" if member.issym() or member.islnk() else
                    "a directory" if member.isdir() else "not a plain file")
            raise PackError(f"member {member.name!r}: {kind}; a pack holds plain files only")
        yield member, path


def _read_info(tar: tarfile.TarFile) -> tuple[dict[str, Any], Iterator[Any]]:
    members = _members(tar)
    first = next(members, None)
    if first is None or first[0].name != PACK_INFO:
        raise PackError(f"not a pack: its first member is not {PACK_INFO}")
    f = tar.extractfile(first[0])
    assert f is not None
    try:
        info = json.loads(f.read(1 << 24))
    except json.JSONDecodeError as exc:
        raise PackError(f"{PACK_INFO} is not valid JSON ({exc})") from exc
    if not isinstance(info, dict) or info.get("format") != PACK_FORMAT \
            or not isinstance(info.get("files"), dict):
        raise PackError(f"{PACK_INFO}: not a pack of format {PACK_FORMAT}")
    for name in info["files"]:
        safe_member_path(name)
    return info, members


def _copy_checked(src: IO[bytes], dest: Path, expected: str) -> None:
    """``src`` to ``dest`` through a temp file beside it, replacing ``dest`` only if its
    sha256 is ``expected``."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp")
    tmp = Path(tmp_name)
    h = hashlib.sha256()
    try:
        with os.fdopen(fd, "wb") as f:
            for block in iter(lambda: src.read(1 << 20), b""):
                h.update(block)
                f.write(block)
        if h.hexdigest() != expected:
            raise PackError(f"{dest.name}: its bytes in the tarball do not match its sha256 "
                            f"in {PACK_INFO}")
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class Unpacked:
    into: Path
    written: list[str]
    unchanged: list[str]


def unpack(tarball: str | Path, into: str | Path | None = None, sha256: str | None = None,
           overwrite: bool = False) -> Unpacked:
    """Check and unpack ``tarball`` into ``into`` (default: the run path it records)."""
    tarball = Path(tarball)
    if not tarball.is_file():
        raise FileNotFoundError(f"{tarball}: no such file")
    if sha256 is None:
        if not sha_file(tarball).is_file():
            raise PackError(f"{tarball}: no {sha_file(tarball).name} beside it; give --sha256 "
                            "(the hash the pack's maker sent with it)")
        sha256 = sha_file(tarball).read_text().split()[0]
    digest = sha256_file(tarball)
    if digest != sha256.strip().lower():
        raise PackError(f"{tarball}: sha256 {digest[:12]}... is not the expected "
                        f"{sha256[:12]}...; the file was changed or truncated")
    with tarfile.open(tarball, mode="r:gz") as tar:
        info, members = _read_info(tar)
        if into is None:
            safe_member_path(str(info.get("run", "")))
            into = Path(info["run"])
        target = Path(into)
        files: dict[str, str] = info["files"]
        unchanged = sorted(rel for rel in files if (target / rel).is_file()
                           and sha256_file(target / rel) == files[rel])
        differ = sorted(rel for rel in files if (target / rel).exists()
                        and rel not in unchanged)
        if differ and not overwrite:
            raise FileExistsError(f"{target}: {len(differ)} file(s) there differ from the pack's "
                                  f"(first {differ[0]}); nothing was written (--overwrite "
                                  "replaces them)")
        blocked = [rel for rel in files for parent in PurePosixPath(rel).parents
                   if str(parent) != "." and (target / parent).exists()
                   and not (target / parent).is_dir()]
        if blocked or (target.exists() and not target.is_dir()):
            raise PackError(f"{target}: a file stands where the pack has a directory "
                            f"({blocked[0] if blocked else target})")
        written, seen = [], set()
        for member, path in members:
            rel = path.as_posix()
            if rel not in files or rel in seen:
                raise PackError(f"member {rel!r}: not listed in {PACK_INFO}, or listed twice")
            seen.add(rel)
            if rel in unchanged:
                continue
            dest = target / rel
            if dest.is_symlink() or not dest.resolve().is_relative_to(target.resolve()):
                raise PackError(f"{dest}: a link there would lead outside {target}")
            src = tar.extractfile(member)
            assert src is not None
            _copy_checked(src, dest, files[rel])
            os.utime(dest, (member.mtime, member.mtime))
            written.append(rel)
        missing = sorted(set(files) - seen)
        if missing:
            raise PackError(f"{PACK_INFO} lists {missing[0]} (and {len(missing) - 1} more), "
                            "the tarball lacks it")
    return Unpacked(target, written, unchanged)


def cmd_pack(args: argparse.Namespace) -> int:
    done = pack(args.run, args.out)
    print(f"packed {done.files} files ({done.bytes / 2**20:.1f} MiB) of {args.run} into "
          f"{done.tarball}\nsha256 {done.sha256} (also in {sha_file(done.tarball).name})")
    for line in done.left_out:
        print(f"left out: {line}")
    return 0


def cmd_unpack(args: argparse.Namespace) -> int:
    done = unpack(args.tarball, args.into, args.sha256, args.overwrite)
    print(f"unpacked {len(done.written)} files into {done.into} "
          f"({len(done.unchanged)} already there with the same bytes)")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("pack", help="pack a run's files into one tarball with its sha256",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run directory, e.g. models/rotate-z")
    p.add_argument("--out", default=None,
                   help=f"tarball to write (default: ${RUNS_ENV}, else "
                        "~/.local/share/davenport-hrl/runs, /<run>-<UTC time>.tar.gz)")
    p.set_defaults(func=cmd_pack)
    u = sub.add_parser("unpack", help="check a pack's sha256 and unpack it into a run directory")
    u.add_argument("tarball")
    u.add_argument("--into", default=None,
                   help="directory to unpack into (default: the run path the pack records)")
    u.add_argument("--sha256", default=None,
                   help="expected hash of the tarball (default: read from <tarball>.sha256)")
    u.add_argument("--overwrite", action="store_true",
                   help="replace files there whose bytes differ from the pack's")
    u.set_defaults(func=cmd_unpack)

"""Safe extraction of uploaded bundle archives (.tar, .tar.gz/.tgz, .tar.bz2, .tar.xz, .zip).

The format is detected from magic bytes, never from the file name. Members are
checked before any of their bytes are written: only regular files and folders
with relative names inside the target are accepted (no absolute paths, no
``..``, no links, no devices); the member count, the header-claimed total size
and the compression ratio are capped. Data is copied in chunks and counted as
it is written, so a lying header cannot exceed the cap either. Extraction
goes to a hidden temp folder beside ``target_dir`` that is renamed into place
only on success; on any error nothing is left behind.

Tar archives are read as a stream, so a member's header is checked just
before that member is extracted: a bad member found late aborts the whole
extraction and removes what was extracted so far.
"""

from __future__ import annotations

import bz2
import errno
import gzip
import lzma
import os
import re
import secrets
import shutil
import stat
import tarfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal, Self, cast

from services.demo.problems import Problem
from services.demo.schema import MANIFEST

GiB = 1 << 30
MiB = 1 << 20
CHUNK = 1 * MiB
RATIO_FLOOR_BYTES = 1 * MiB  # below this many (claimed) bytes no ratio is suspicious
_IGNORED_TOP = {"__MACOSX"}  # macOS Finder adds these; they are skipped, not extracted
_LOCAL_DISK_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}

ArchiveKind = Literal["tar", "gz", "bz2", "xz", "zip"]


class UnsafeArchiveError(Exception):
    """The archive is unsafe, corrupt or unsupported; nothing was extracted. ``problems`` say why."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        super().__init__("; ".join(str(p) for p in problems))


@dataclass(frozen=True)
class _Limits:
    max_total_bytes: int
    max_members: int
    max_ratio: float | None
    archive_bytes: int


def detect_kind(head: bytes) -> ArchiveKind | None:
    """Archive kind from the first 512 bytes, or None if it is none we accept."""
    if head.startswith(b"\x1f\x8b"):
        return "gz"
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    if head.startswith(b"BZh"):
        return "bz2"
    if head.startswith(b"\xfd7zXZ\x00"):
        return "xz"
    if len(head) >= 262 and head[257:262] == b"ustar":
        return "tar"
    return None


def _safe_parts(name: str) -> tuple[list[str], str | None]:
    """Path components of a member name, or an explanation of why the name is unsafe."""
    if "\x00" in name:
        return [], "name contains a NUL byte"
    normalised = name.replace("\\", "/")
    if normalised.startswith("/") or re.match(r"^[A-Za-z]:", normalised):
        return [], "absolute path"
    parts = [p for p in normalised.split("/") if p not in ("", ".")]
    if ".." in parts:
        return [], "path escapes the target folder with '..'"
    return parts, None


def _ignored(parts: list[str]) -> bool:
    return bool(parts) and (parts[0] in _IGNORED_TOP or parts[-1].startswith("._"))


def _inside(root: Path, parts: list[str]) -> Path:
    dest = root.joinpath(*parts)
    real_root = os.path.realpath(root)
    if not os.path.realpath(dest).startswith(real_root + os.sep):
        raise UnsafeArchiveError([Problem("/".join(parts), "would be written outside the target", "")])
    return dest


class _Budget:
    """Claimed and actually written byte counts against the caps."""

    def __init__(self, limits: _Limits, archive_name: str):
        self.limits = limits
        self.name = archive_name
        self.claimed = 0
        self.written = 0
        self.members = 0

    def fail(self, member: str, problem: str, hint: str) -> UnsafeArchiveError:
        return UnsafeArchiveError([Problem(f"{self.name}:{member}" if member else self.name, problem, hint)])

    def count_member(self, member: str) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise self.fail(
                member, f"more than {self.limits.max_members} members", "bundle fewer files per archive"
            )

    def claim(self, member: str, size: int) -> None:
        self.claimed += size
        lim = self.limits
        if self.claimed > lim.max_total_bytes:
            raise self.fail(
                member,
                f"members claim {self.claimed} bytes in all, above the {lim.max_total_bytes}-byte cap",
                "upload a smaller bundle (shorter demo, lower resolution)",
            )
        if lim.max_ratio is not None and self.claimed > RATIO_FLOOR_BYTES:
            ratio = self.claimed / max(1, lim.archive_bytes)
            if ratio > lim.max_ratio:
                raise self.fail(
                    member,
                    f"expands {ratio:.0f}x ({self.claimed} bytes from a {lim.archive_bytes}-byte archive), "
                    f"above the {lim.max_ratio:g}x limit: a compression bomb",
                    "bundles hold PNG/MP4 media that barely compress; check what was archived",
                )

    def copy(self, member: str, src: IO[bytes], dest: Path, claimed_size: int) -> None:
        fd = os.open(dest, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
        with os.fdopen(fd, "wb") as out:
            written = 0
            while chunk := src.read(CHUNK):
                written += len(chunk)
                self.written += len(chunk)
                if written > claimed_size:
                    raise self.fail(member, f"holds more than the {claimed_size} bytes its header claims", "")
                if self.written > self.limits.max_total_bytes:
                    raise self.fail(
                        member, f"extracted data exceeds the {self.limits.max_total_bytes}-byte cap", ""
                    )
                out.write(chunk)
        if written != claimed_size:
            raise self.fail(
                member, f"holds {written} bytes, its header claims {claimed_size}", "the archive is damaged"
            )


# ---- tar -------------------------------------------------------------------------


def _tar_type(member: tarfile.TarInfo) -> str:
    if member.issym():
        return f"symbolic link to {member.linkname!r}"
    if member.islnk():
        return f"hard link to {member.linkname!r}"
    if member.ischr() or member.isblk():
        return "device file"
    if member.isfifo():
        return "FIFO"
    if member.issparse():
        return "sparse file"
    return f"unsupported member type {member.type!r}"


_END_MARKER = "_wanda_end_marker"  # attribute set on the TarFile once the end-of-archive block was read
MAX_TRAILING_BYTES = 64 * MiB  # decompressed bytes tolerated after the end-of-archive marker


class _CheckedTarInfo(tarfile.TarInfo):
    """Records whether iteration stopped at a real end-of-archive marker: :mod:`tarfile` silently
    ends the member list at a truncated or garbled header, which would hide a damaged upload."""

    @classmethod
    def fromtarfile(cls, tf: tarfile.TarFile) -> Self:
        try:
            return super().fromtarfile(tf)
        except tarfile.HeaderError as exc:
            if type(exc).__name__ == "EOFHeaderError":  # a zero block: the end-of-archive marker
                setattr(tf, _END_MARKER, True)
            raise


def _decompressed(f: IO[bytes], kind: ArchiveKind) -> IO[bytes]:
    # The stdlib file readers (unlike tarfile's own stream) verify the trailer and CRC at the end
    # and raise EOFError on truncation.
    if kind == "gz":
        return cast(IO[bytes], gzip.GzipFile(fileobj=f, mode="rb"))
    if kind == "bz2":
        return cast(IO[bytes], bz2.BZ2File(f, mode="rb"))
    if kind == "xz":
        return cast(IO[bytes], lzma.LZMAFile(f, mode="rb"))
    return f


def _extract_tar(archive: Path, kind: ArchiveKind, root: Path, budget: _Budget) -> None:
    problems: list[Problem] = []
    seen: set[str] = set()
    with (
        open(archive, "rb") as f,
        _decompressed(f, kind) as stream,
        tarfile.open(fileobj=stream, mode="r|", tarinfo=_CheckedTarInfo) as tf,
    ):
        for member in tf:
            name = member.name
            budget.count_member(name)
            parts, unsafe = _safe_parts(name)
            where = f"{budget.name}:{name}"
            if unsafe:
                problems.append(Problem(where, unsafe, "archive the bundle folder with relative paths"))
                continue
            if not parts or _ignored(parts):
                continue
            key = "/".join(parts)
            if member.isdir():
                _inside(root, parts).mkdir(parents=True, exist_ok=True)
                continue
            if not member.isreg() or member.issparse():
                problems.append(
                    Problem(where, _tar_type(member), "archive plain files only (no links or devices)")
                )
                continue
            if key in seen:
                problems.append(Problem(where, "appears twice", "archive each file once"))
                continue
            seen.add(key)
            budget.claim(name, member.size)
            if problems:
                continue  # the archive is rejected anyway; keep reading headers to report every problem
            dest = _inside(root, parts)
            dest.parent.mkdir(parents=True, exist_ok=True)
            src = tf.extractfile(member)
            if src is None:
                problems.append(Problem(where, "has no data", "the archive is damaged"))
                continue
            budget.copy(name, src, dest, member.size)
        if not getattr(tf, _END_MARKER, False):
            raise budget.fail(
                "",
                "truncated or corrupt: the member list ends without an end-of-archive marker",
                "upload the complete archive again",
            )
        trailing = 0
        while chunk := stream.read(CHUNK):  # reach the end of the compressed stream: checks its CRC
            trailing += len(chunk)
            if trailing > MAX_TRAILING_BYTES:
                raise budget.fail(
                    "", "too much data after the end-of-archive marker", "upload a plain archive"
                )
    if problems:
        raise UnsafeArchiveError(problems)


# ---- zip -------------------------------------------------------------------------


def _zip_type(info: zipfile.ZipInfo) -> str | None:
    """Why a zip member is not a plain file or folder, from its Unix mode bits (if any)."""
    mode = info.external_attr >> 16
    if stat.S_IFMT(mode) == 0 or stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None  # no type bits (non-Unix archivers, or permissions only): a plain member
    if stat.S_ISLNK(mode):
        return "symbolic link"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device file"
    if stat.S_ISFIFO(mode):
        return "FIFO"
    return f"unsupported file type (mode {mode:o})"


def _zip_members(zf: zipfile.ZipFile, budget: _Budget) -> Iterator[tuple[zipfile.ZipInfo, list[str]]]:
    """Every member checked from the central directory before anything is extracted."""
    problems: list[Problem] = []
    accepted: list[tuple[zipfile.ZipInfo, list[str]]] = []
    seen: set[str] = set()
    infos = zf.infolist()
    if len(infos) > budget.limits.max_members:
        raise budget.fail("", f"{len(infos)} members, above the {budget.limits.max_members} limit", "")
    for info in infos:
        where = f"{budget.name}:{info.filename}"
        parts, unsafe = _safe_parts(info.filename)
        if unsafe:
            problems.append(Problem(where, unsafe, "archive the bundle folder with relative paths"))
            continue
        if not parts or _ignored(parts):
            continue
        bad_type = _zip_type(info)
        if bad_type:
            problems.append(Problem(where, bad_type, "archive plain files only (no links or devices)"))
            continue
        if info.flag_bits & 0x1:
            problems.append(Problem(where, "is encrypted", "upload an unencrypted archive"))
            continue
        key = "/".join(parts)
        if key in seen:
            problems.append(Problem(where, "appears twice", "archive each file once"))
            continue
        seen.add(key)
        ratio_limit = budget.limits.max_ratio
        if (
            ratio_limit is not None
            and info.file_size > RATIO_FLOOR_BYTES
            and info.file_size / max(1, info.compress_size) > ratio_limit
        ):
            ratio = info.file_size / max(1, info.compress_size)
            problems.append(
                Problem(
                    where,
                    f"expands {ratio:.0f}x ({info.compress_size} -> {info.file_size} bytes), above the "
                    f"{ratio_limit:g}x limit: a compression bomb",
                    "bundles hold PNG/MP4 media that barely compress; check what was archived",
                )
            )
            continue
        if not info.is_dir():
            budget.claim(info.filename, info.file_size)
        accepted.append((info, parts))
    if problems:
        raise UnsafeArchiveError(problems)
    yield from accepted


def _extract_zip(archive: Path, root: Path, budget: _Budget) -> None:
    with zipfile.ZipFile(archive) as zf:
        for info, parts in list(_zip_members(zf, budget)):
            dest = _inside(root, parts)
            if info.is_dir():
                dest.mkdir(parents=True, exist_ok=True)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src:
                budget.copy(info.filename, src, dest, info.file_size)


# ---- entry point -------------------------------------------------------------------


def bundle_root(extracted: Path) -> Path:
    """The bundle folder inside an extracted archive: its single top-level folder holding
    ``manifest.json``, if that is how it was archived, else the extraction root itself."""
    entries = list(extracted.iterdir())
    if len(entries) == 1 and entries[0].is_dir() and (entries[0] / MANIFEST).is_file():
        return entries[0]
    return extracted


def safe_extract(
    archive: Path,
    target_dir: Path,
    *,
    max_total_bytes: int = 20 * GiB,
    max_members: int = 200_000,
    max_ratio: float | None = 200.0,
) -> Path:
    """Extract ``archive`` into ``target_dir`` (created; must not exist or be empty) and return the
    bundle folder (see :func:`bundle_root`). Raises :class:`UnsafeArchiveError` for unsafe, corrupt or
    unsupported archives, leaving no files behind; ``FileExistsError`` if ``target_dir`` is not empty.
    """
    archive = Path(archive)
    target_dir = Path(target_dir)
    name = archive.name
    if not archive.is_file():
        raise UnsafeArchiveError([Problem(name, "not a file", "upload the archive file")])
    if target_dir.exists() and (not target_dir.is_dir() or any(target_dir.iterdir())):
        raise FileExistsError(f"{target_dir} exists and is not an empty folder")
    with open(archive, "rb") as f:
        head = f.read(512)
    kind = detect_kind(head)
    if kind is None:
        raise UnsafeArchiveError(
            [
                Problem(
                    name,
                    "not a supported archive (tar, tar.gz, tar.bz2, tar.xz or zip)",
                    "archive the bundle folder",
                )
            ]
        )
    limits = _Limits(max_total_bytes, max_members, max_ratio, archive.stat().st_size)
    budget = _Budget(limits, name)
    target_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = target_dir.parent / f".{target_dir.name}.extract-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        if kind == "zip":
            _extract_zip(archive, tmp, budget)
        else:
            _extract_tar(archive, kind, tmp, budget)
        if budget.claimed == 0 and not any(tmp.iterdir()):
            raise UnsafeArchiveError([Problem(name, "the archive is empty", "archive the bundle folder")])
        if target_dir.is_dir():
            target_dir.rmdir()
        os.rename(tmp, target_dir)
    except UnsafeArchiveError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if exc.errno in _LOCAL_DISK_ERRORS:
            raise  # our disk, not the user's archive
        raise UnsafeArchiveError([_corrupt(name, exc)]) from exc
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if not isinstance(exc, Exception):
            raise  # KeyboardInterrupt and friends
        raise UnsafeArchiveError([_corrupt(name, exc)]) from exc
    return bundle_root(target_dir)


def _corrupt(name: str, exc: BaseException) -> Problem:
    detail = str(exc) or type(exc).__name__
    return Problem(
        name, f"corrupt or truncated archive ({type(exc).__name__}: {detail[:200]})", "upload it again"
    )

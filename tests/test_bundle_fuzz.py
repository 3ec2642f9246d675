"""Hostile input: nasty archives for safe_extract and mutated manifests for validate_bundle.

Every failure must be a typed error with located problems, and nothing may be
written outside the target folder (the parent folder is compared before/after).
"""

from __future__ import annotations

import io
import json
import shutil
import stat
import struct
import tarfile
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import pytest
from bundle_factory import FactoryBundle, make_bundle
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.demo import schema
from services.demo.archive import GiB, UnsafeArchiveError, safe_extract
from services.demo.problems import Problem
from services.demo.validate import validate_bundle

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> FactoryBundle:
    return make_bundle(tmp_path_factory.mktemp("fuzz") / "bundle")


@pytest.fixture(scope="module")
def archives(pristine: FactoryBundle, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The pristine bundle archived as tar, tar.gz and zip (with a top-level ``bundle/`` folder)."""
    out = tmp_path_factory.mktemp("archives")
    made = {}
    for kind, mode in (("tar", "w"), ("tgz", "w:gz")):
        path = out / f"bundle.{kind}"
        with tarfile.open(path, mode) as tf:  # type: ignore[call-overload]
            tf.add(pristine.path, arcname="bundle")
        made[kind] = path
    path = out / "bundle.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(pristine.path.rglob("*")):
            zf.write(f, f"bundle/{f.relative_to(pristine.path)}")
    made["zip"] = path
    return made


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def tar_bytes(members: list[tuple[tarfile.TarInfo, bytes | None]], mode: str = "w") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode, format=tarfile.PAX_FORMAT) as tf:  # type: ignore[call-overload]
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def file_member(name: str, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
    return tarfile.TarInfo(name), data


def special_member(name: str, kind: bytes, linkname: str = "") -> tuple[tarfile.TarInfo, None]:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = linkname
    return info, None


def zip_bytes(members: list[tuple[str | zipfile.ZipInfo, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return buf.getvalue()


def rejected(tmp_path: Path, data: bytes, **limits: Any) -> list[Problem]:
    """Extract ``data`` expecting rejection; assert that nothing at all was left in the work folder."""
    upload = tmp_path / "upload.bin"
    upload.write_bytes(data)
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    before = tree(tmp_path)
    with pytest.raises(UnsafeArchiveError) as err:
        safe_extract(upload, work / "target", **limits)
    assert tree(tmp_path) == before, "safe_extract left files behind"
    assert list(work.iterdir()) == []
    assert err.value.problems and all(
        isinstance(p, Problem) and p.where and p.problem for p in err.value.problems
    )
    return err.value.problems


# ---- valid archives -----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["tar", "tgz", "zip"])
def test_valid_archive_extracts_to_a_valid_bundle(
    kind: str, archives: dict[str, Path], tmp_path: Path
) -> None:
    upload = tmp_path / "upload.dat"  # no telling extension: the kind comes from magic bytes
    shutil.copy(archives[kind], upload)
    root = safe_extract(upload, tmp_path / "work" / "target")
    assert root == tmp_path / "work" / "target" / "bundle"
    assert validate_bundle(root) == []
    assert sorted(p.name for p in (tmp_path / "work").iterdir()) == ["target"]


def test_archive_without_top_folder_returns_the_root(pristine: FactoryBundle, tmp_path: Path) -> None:
    upload = tmp_path / "flat.tar.gz"
    with tarfile.open(upload, "w:gz") as tf:
        for f in sorted(pristine.path.iterdir()):
            tf.add(f, arcname=f.name)
    root = safe_extract(upload, tmp_path / "target")
    assert root == tmp_path / "target"
    assert validate_bundle(root) == []


def test_macos_resource_forks_are_skipped(tmp_path: Path) -> None:
    data = zip_bytes(
        [("b/manifest.json", b"{}"), ("__MACOSX/b/._manifest.json", b"junk"), ("b/._x", b"junk")]
    )
    (tmp_path / "u.zip").write_bytes(data)
    root = safe_extract(tmp_path / "u.zip", tmp_path / "t")
    assert root == tmp_path / "t" / "b"
    assert tree(tmp_path / "t") == {"b", "b/manifest.json"}


def test_target_must_be_empty(archives: dict[str, Path], tmp_path: Path) -> None:
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "x").write_text("keep me")
    with pytest.raises(FileExistsError):
        safe_extract(archives["zip"], tmp_path / "t")
    assert tree(tmp_path) == {"t", "t/x"}


# ---- garbage --------------------------------------------------------------------------


@FUZZ
@given(data=st.binary(max_size=2048))
def test_random_bytes_are_rejected(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        rejected(Path(d), data)


@pytest.mark.parametrize("data", [b"", b"hello world", b"\x1f\x8b", b"PK\x03\x04" + b"\x00" * 30])
def test_tiny_garbage_is_rejected(data: bytes, tmp_path: Path) -> None:
    rejected(tmp_path, data)


def test_not_a_file(tmp_path: Path) -> None:
    with pytest.raises(UnsafeArchiveError, match="not a file"):
        safe_extract(tmp_path / "missing.tar", tmp_path / "t")


def test_empty_archive_is_rejected(tmp_path: Path) -> None:
    problems = rejected(tmp_path, zip_bytes([]))
    assert "empty" in problems[0].problem


@pytest.mark.parametrize("kind", ["tgz", "zip"])
@FUZZ
@given(fraction=st.floats(0.0, 0.995))
def test_truncated_archives_are_rejected(kind: str, fraction: float, archives: dict[str, Path]) -> None:
    data = archives[kind].read_bytes()
    with tempfile.TemporaryDirectory() as d:
        problems = rejected(Path(d), data[: int(len(data) * fraction)])
        assert any(("corrupt" in p.problem) or ("not a supported" in p.problem) for p in problems)


@pytest.mark.parametrize("kind", ["tar", "tgz", "zip"])
@FUZZ
@given(flips=st.lists(st.tuples(st.floats(0.0, 0.9999), st.integers(1, 255)), min_size=1, max_size=8))
def test_mutated_archives_never_escape(
    kind: str, flips: list[tuple[float, int]], archives: dict[str, Path]
) -> None:
    data = bytearray(archives[kind].read_bytes())
    for where, xor in flips:
        data[int(where * len(data))] ^= xor
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        upload = work / "upload.bin"
        upload.write_bytes(bytes(data))
        try:
            root = safe_extract(upload, work / "t")
        except UnsafeArchiveError as exc:
            assert exc.problems
            assert tree(work) == {"upload.bin"}
        else:
            assert root.is_relative_to(work / "t")
            assert {p.split("/")[0] for p in tree(work)} <= {"upload.bin", "t"}
            assert all(not p.is_symlink() for p in (work / "t").rglob("*"))
            validate_bundle(root)  # whatever survived, validating it must not crash


# ---- unsafe members ----------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["tar", "zip"])
def test_zip_slip_is_rejected(fmt: str, tmp_path: Path) -> None:
    members = [("bundle/manifest.json", b"{}"), ("bundle/../../evil", b"pwned")]
    data = tar_bytes([file_member(n, d) for n, d in members]) if fmt == "tar" else zip_bytes(list(members))
    problems = rejected(tmp_path, data)
    assert problems[0].where == "upload.bin:bundle/../../evil"
    assert "escapes" in problems[0].problem
    assert not list(tmp_path.parent.glob("**/evil"))


@pytest.mark.parametrize("fmt", ["tar", "zip"])
@pytest.mark.parametrize("name", ["/tmp/evil_abs", "C:/evil", "\\\\server\\evil"])
def test_absolute_paths_are_rejected(fmt: str, name: str, tmp_path: Path) -> None:
    data = tar_bytes([file_member(name, b"x")]) if fmt == "tar" else zip_bytes([(name, b"x")])
    problems = rejected(tmp_path, data)
    assert "absolute path" in problems[0].problem


@pytest.mark.parametrize(
    ("kind", "linkname", "expect"),
    [
        (tarfile.SYMTYPE, "/etc/passwd", "symbolic link"),
        (tarfile.SYMTYPE, "../../outside", "symbolic link"),
        (tarfile.LNKTYPE, "bundle/manifest.json", "hard link"),
        (tarfile.CHRTYPE, "", "device file"),
        (tarfile.BLKTYPE, "", "device file"),
        (tarfile.FIFOTYPE, "", "FIFO"),
    ],
)
def test_tar_links_and_devices_are_rejected(kind: bytes, linkname: str, expect: str, tmp_path: Path) -> None:
    data = tar_bytes([file_member("bundle/manifest.json", b"{}"), special_member("bundle/x", kind, linkname)])
    problems = rejected(tmp_path, data)
    assert problems[0].where == "upload.bin:bundle/x"
    assert expect in problems[0].problem


def test_symlink_followed_by_write_through_it_is_rejected(tmp_path: Path) -> None:
    # the classic two-step escape: a link to the outside, then a file "inside" the link
    data = tar_bytes(
        [special_member("bundle/link", tarfile.SYMTYPE, str(tmp_path)), file_member("bundle/link/x", b"")]
    )
    rejected(tmp_path, data)
    assert not (tmp_path / "x").exists()


def test_zip_symlink_is_rejected(tmp_path: Path) -> None:
    info = zipfile.ZipInfo("bundle/link")
    info.create_system = 3
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    problems = rejected(tmp_path, zip_bytes([("bundle/manifest.json", b"{}"), (info, b"/etc/passwd")]))
    assert problems[0].where == "upload.bin:bundle/link" and "symbolic link" in problems[0].problem


def test_duplicate_members_are_rejected(tmp_path: Path) -> None:
    data = tar_bytes([file_member("b/manifest.json", b"{}"), file_member("b/./manifest.json", b"{evil}")])
    assert "appears twice" in rejected(tmp_path, data)[0].problem


def test_file_then_folder_of_the_same_name_is_rejected(tmp_path: Path) -> None:
    rejected(tmp_path, tar_bytes([file_member("b/a", b"x"), file_member("b/a/c", b"y")]))


# ---- size caps and bombs -------------------------------------------------------------------


def huge_member_tar(claimed: int) -> bytes:
    """A valid first member, then a header claiming ``claimed`` bytes followed by almost no data."""
    head = tar_bytes([file_member("bundle/manifest.json", b"{}")])[
        : -1024 * 9
    ]  # drop the end-of-archive blocks
    head = head[: len(head) - len(head) % 512]
    info = tarfile.TarInfo("bundle/huge.bin")
    info.size = claimed
    return head + info.tobuf(format=tarfile.PAX_FORMAT) + b"\x00" * 4096


def test_tar_header_claiming_10gb_is_rejected_before_extracting(tmp_path: Path) -> None:
    data = huge_member_tar(10 * 10**9)
    assert len(data) < 20_000
    problems = rejected(tmp_path, data, max_total_bytes=1 * GiB)
    assert problems[0].where == "upload.bin:bundle/huge.bin"
    assert "claim 10000000002 bytes in all, above the 1073741824-byte cap" in problems[0].problem
    # under the default 20 GiB cap the same header is caught as a compression bomb by its ratio
    assert "compression bomb" in rejected(tmp_path, data)[0].problem
    # and with no ratio limit, the missing data is found while copying; nothing is left behind either way
    assert "corrupt or truncated" in rejected(tmp_path, data, max_ratio=None)[0].problem


def test_zip_bomb_is_rejected(tmp_path: Path) -> None:
    data = zip_bytes([("bundle/manifest.json", b"{}"), ("bundle/zeros.bin", b"\x00" * (20 * 2**20))])
    assert len(data) < 100_000
    problems = rejected(tmp_path, data)
    assert problems[0].where == "upload.bin:bundle/zeros.bin"
    assert "compression bomb" in problems[0].problem


def test_tar_gz_bomb_is_rejected(tmp_path: Path) -> None:
    data = tar_bytes([file_member("bundle/zeros.bin", b"\x00" * (20 * 2**20))], mode="w:gz")
    assert "compression bomb" in rejected(tmp_path, data)[0].problem


def test_lying_zip_header_is_caught(tmp_path: Path) -> None:
    payload = bytes(range(256)) * 64  # 16 KiB
    data = bytearray(zip_bytes([("bundle/data.bin", payload)]))
    for sig, offset in (
        (b"PK\x03\x04", 22),
        (b"PK\x01\x02", 24),
    ):  # uncompressed size in local + central headers
        pos = data.index(sig)
        struct.pack_into("<I", data, pos + offset, 100)
    rejected(tmp_path, bytes(data))


def test_total_size_cap(tmp_path: Path) -> None:
    data = zip_bytes([("b/one", b"1" * 600), ("b/two", b"2" * 600)])
    problems = rejected(tmp_path, data, max_total_bytes=1000)
    assert "above the 1000-byte cap" in problems[0].problem
    safe_extract(tmp_path / "upload.bin", tmp_path / "ok", max_total_bytes=1200)


def test_member_count_cap(tmp_path: Path) -> None:
    data = tar_bytes([file_member(f"b/{i}", b"") for i in range(10)])
    assert "more than 5 members" in rejected(tmp_path, data, max_members=5)[0].problem
    data = zip_bytes([(f"b/{i}", b"") for i in range(10)])
    assert "above the 5 limit" in rejected(tmp_path, data, max_members=5)[0].problem


# ---- manifests and states for the validator ------------------------------------------------

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**40), 2**40)
    | st.floats(allow_nan=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def mutate(doc: Any, data: st.DataObject) -> Any:
    """Replace, delete or add one value somewhere in a JSON document."""
    if isinstance(doc, dict) and doc and data.draw(st.booleans()):
        key = data.draw(st.sampled_from(sorted(doc)))
        op = data.draw(st.sampled_from(["descend", "replace", "delete"]))
        if op == "delete":
            del doc[key]
        elif op == "replace":
            doc[key] = data.draw(json_values)
        else:
            doc[key] = mutate(doc[key], data)
        return doc
    if isinstance(doc, list) and doc and data.draw(st.booleans()):
        i = data.draw(st.integers(0, len(doc) - 1))
        doc[i] = mutate(doc[i], data)
        return doc
    if isinstance(doc, dict) and data.draw(st.booleans()):
        doc[data.draw(st.text(max_size=8))] = data.draw(json_values)
        return doc
    return data.draw(json_values)


@pytest.fixture(scope="module")
def fuzz_bundle(pristine: FactoryBundle, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fuzz_manifest") / "bundle"
    shutil.copytree(pristine.path, path)
    return path


@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_mutated_manifests_never_crash_the_validator(
    pristine: FactoryBundle, fuzz_bundle: Path, data: st.DataObject
) -> None:
    original = json.loads((pristine.path / schema.MANIFEST).read_text())
    for _ in range(data.draw(st.integers(1, 3))):
        original = mutate(original, data)
    (fuzz_bundle / schema.MANIFEST).write_text(json.dumps(original))
    problems = validate_bundle(fuzz_bundle)
    assert all(isinstance(p, Problem) and p.where and p.problem and p.hint for p in problems)


@settings(max_examples=30, deadline=None)
@given(blob=st.binary(max_size=600), target=st.sampled_from([schema.MANIFEST, schema.STATES]))
def test_garbage_files_never_crash_the_validator(
    pristine: FactoryBundle, fuzz_bundle: Path, blob: bytes, target: str
) -> None:
    for name in (schema.MANIFEST, schema.STATES):
        shutil.copy(pristine.path / name, fuzz_bundle / name)
    (fuzz_bundle / target).write_bytes(blob)
    problems = validate_bundle(fuzz_bundle)
    assert any(p.where.startswith(target) for p in problems)

"""Media checks of :func:`services.demo.validate.validate_bundle`: RGB, depth and masks.

Every frame file must exist; decoding is sampled (first, last and ~20 evenly
spaced frames) unless ``full``. Videos are counted by demuxing and their first
and last frames decoded.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from services.demo import schema
from services.demo.media import MediaError, decode_last_frame, iter_video, probe_video, read_png
from services.demo.problems import ProblemCollector, problems_from_validation_error
from services.demo.schema import CameraInfo, Manifest, MaskRLE

SAMPLE_FRAMES = 20
_FRAME_NAME = re.compile(r"(\d{6,9})\.png")

FolderKind = Literal["rgb", "depth", "mask"]


def sample_indices(n: int, k: int = SAMPLE_FRAMES) -> list[int]:
    """First, last and about ``k`` evenly spaced frame indices of ``n`` frames."""
    if n <= 0:
        return []
    return [int(i) for i in np.unique(np.round(np.linspace(0, n - 1, min(n, k + 2))).astype(np.int64))]


def frame_ranges(frames: NDArray[np.intp] | list[int], limit: int = 6) -> str:
    """Compact text for sorted frame indices: ``3-9, 12, 15-20, ...``."""
    idx = np.asarray(frames, dtype=np.int64)
    if idx.size == 0:
        return ""
    breaks = np.flatnonzero(np.diff(idx) != 1)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in zip(starts[:limit], ends[:limit], strict=True)]
    return ", ".join(parts) + (", ..." if starts.size > limit else "")


@dataclass
class _Scan:
    present: NDArray[np.bool_]
    extras: list[tuple[str, str]] = field(default_factory=list)  # (file name, why it does not belong)


def _scan_frames(folder: Path, n: int) -> _Scan:
    scan = _Scan(np.zeros(n, dtype=bool))
    with os.scandir(folder) as entries:
        for entry in entries:
            if entry.is_symlink():
                scan.extras.append((entry.name, "is a symbolic link; bundles hold plain files only"))
                continue
            match = _FRAME_NAME.fullmatch(entry.name)
            if match is None or not entry.is_file() or schema.frame_file_name(int(match[1])) != entry.name:
                scan.extras.append((entry.name, "is not a frame file (expected <frame:06d>.png)"))
            elif int(match[1]) >= n:
                scan.extras.append((entry.name, f"is frame {int(match[1])}, beyond n_frames {n}"))
            else:
                scan.present[int(match[1])] = True
    return scan


def _describe(image: NDArray[Any]) -> str:
    channels = 1 if image.ndim == 2 else image.shape[2]
    return f"{image.dtype.itemsize * 8}-bit {channels}-channel {image.shape[1]}x{image.shape[0]}"


def _image_defect(image: NDArray[Any], kind: FolderKind, cam: CameraInfo) -> tuple[str, str] | None:
    """``(class, message)`` of what is wrong with a decoded frame, if anything."""
    if kind == "depth" and (image.dtype != np.uint16 or image.ndim != 2):
        return "dtype", f"depth must be a 16-bit single-channel PNG (uint16 mm), got {_describe(image)}"
    if kind == "rgb" and (image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3):
        return "dtype", f"RGB frames must be 8-bit 3-channel PNGs, got {_describe(image)}"
    if kind == "mask" and (image.dtype != np.uint8 or image.ndim != 2):
        return "dtype", f"masks must be 8-bit single-channel PNGs, got {_describe(image)}"
    if image.shape[:2] != (cam.height, cam.width):
        return "resolution", (
            f"resolution {image.shape[1]}x{image.shape[0]} differs from the camera's {cam.width}x{cam.height}"
        )
    return None


_HINTS = {
    "missing": "every frame 0..n_frames-1 needs its file (or fix n_frames)",
    "extra": "remove files that are not frames of this bundle (or fix n_frames)",
    "unreadable": "the file is damaged; re-export it",
    "dtype": "write RGB as 8-bit RGB, depth as 16-bit millimetres (BundleWriter does both)",
    "resolution": "write frames at the resolution declared in manifest.json cameras.<cam>",
}


def _more(what: str) -> Callable[[int], str]:
    return lambda rest: f"{rest} more {what}"


def _check_frame_folder(
    out: ProblemCollector, root: Path, rel: str, kind: FolderKind, cam: CameraInfo, n: int, full: bool
) -> _Scan | None:
    """Existence of every frame file in ``root/rel`` and decoding of a sample (all with ``full``)."""
    folder = root / rel
    if not folder.is_dir():
        out.add(f"{rel}/", "missing folder", f"write the {kind} frames 000000.png .. of every frame")
        return None
    scan = _scan_frames(folder, n)
    label = {"rgb": "RGB frame", "depth": "depth frame", "mask": "mask"}[kind]
    if kind != "mask":  # masks are only required in contact segments (checked separately)
        missing = np.flatnonzero(~scan.present)
        out.limited(
            [(f"{rel}/{schema.frame_file_name(int(i))}", f"missing {label} {int(i)}") for i in missing[:3]],
            int(missing.size),
            _HINTS["missing"],
            f"{rel}/",
            lambda rest: (
                f"{rest} more missing {label}s ({missing.size} of {n}: frames {frame_ranges(missing)})"
            ),
        )
    out.limited(
        [(f"{rel}/{name}", f"unexpected file: {why}") for name, why in scan.extras[:3]],
        len(scan.extras),
        _HINTS["extra"],
        f"{rel}/",
        lambda rest: f"{rest} more unexpected files",
    )
    candidates = range(n) if full else sample_indices(n)
    defects: dict[str, list[tuple[str, str]]] = {"unreadable": [], "dtype": [], "resolution": []}
    for i in candidates:
        if not scan.present[i]:
            continue
        where = f"{rel}/{schema.frame_file_name(i)}"
        try:
            image = read_png(root / where)
        except MediaError:
            defects["unreadable"].append((where, "corrupt or unreadable image"))
            continue
        defect = _image_defect(image, kind, cam)
        if defect is not None:
            defects[defect[0]].append((where, defect[1]))
    for cls, items in defects.items():
        out.limited(items, len(items), _HINTS[cls], f"{rel}/", _more(f"decoded frames: {cls}"))
    return scan


def _check_video(out: ProblemCollector, root: Path, name: str, cam: CameraInfo, n: int, full: bool) -> None:
    rel = schema.rgb_video_path(name)
    path = root / rel
    if not path.is_file():
        out.add(rel, "missing", f"write the RGB video of camera {name} (or declare rgb: frames)")
        return
    try:
        probe = probe_video(path)
    except MediaError as exc:
        out.add(rel, f"corrupt or unreadable video ({str(exc).split(': ', 1)[-1]})", "re-encode the video")
        return
    if (probe.width, probe.height) != (cam.width, cam.height):
        out.add(
            rel,
            f"resolution {probe.width}x{probe.height} differs from the camera's {cam.width}x{cam.height}",
            _HINTS["resolution"],
        )
    if probe.n_frames != n:
        out.add(
            rel,
            f"has {probe.n_frames} frames, manifest.n_frames is {n}",
            "encode exactly one frame per frame",
        )
    try:
        if full:
            decoded = sum(1 for _ in iter_video(path))
            if decoded != probe.n_frames:
                out.add(rel, f"only {decoded} of {probe.n_frames} frames decode", "re-encode the video")
        else:
            with contextlib.closing(iter_video(path)) as frames:
                if next(frames, None) is None:
                    out.add(rel, "no frame decodes", "re-encode the video")
                    return
            decode_last_frame(path)
    except MediaError as exc:
        out.add(rel, f"corrupt video: {str(exc).split(': ', 1)[-1]}", "re-encode the video")


# ---- masks -------------------------------------------------------------------


def _load_rle(out: ProblemCollector | None, root: Path, rel: str) -> MaskRLE | None:
    try:
        return MaskRLE.model_validate_json((root / rel).read_bytes())
    except ValidationError as exc:
        if out is not None:
            out.extend(problems_from_validation_error(exc, rel))
    except (OSError, ValueError) as exc:
        if out is not None:
            out.add(rel, f"unreadable ({exc})", 'rewrite it as JSON {"size": [h, w], "frames": {...}}')
    return None


def _check_mask_files(
    out: ProblemCollector, root: Path, m: Manifest, name: str, cam: CameraInfo, full: bool
) -> None:
    rel_dir = schema.masks_dir(name)
    folder = root / rel_dir
    if not folder.is_dir():
        return
    objects = m.object_names()
    with os.scandir(folder) as it:
        entries = sorted(it, key=lambda e: e.name)
    for entry in entries:
        rel = f"{rel_dir}/{entry.name}"
        if entry.is_symlink():
            out.add(rel, "is a symbolic link", "bundles hold plain files only")
            continue
        if entry.is_dir():
            obj, fmt = entry.name, "png"
        elif entry.name.endswith(".rle.json"):
            obj, fmt = entry.name[: -len(".rle.json")], "rle"
        else:
            out.add(
                rel, "unexpected file", "masks are <object>/<frame>.png folders or <object>.rle.json files"
            )
            continue
        if obj not in objects:
            out.add(
                rel, f"masks of unknown object {obj!r}", f"add it to manifest.objects ({objects}) or remove"
            )
            continue
        if fmt != cam.mask_format:
            out.add(
                rel,
                f"{fmt} masks, but camera {name} declares mask_format {cam.mask_format!r}",
                "store masks in the declared format (or change mask_format)",
            )
            continue
        if fmt == "png":
            _check_frame_folder(out, root, rel, "mask", cam, m.n_frames, full)
            continue
        doc = _load_rle(out, root, rel)
        if doc is None:
            continue
        bad = doc.bad_frames()
        out.limited(
            [(f"{rel}:frames.{f}", why) for f, why in bad[:3]],
            len(bad),
            "re-encode the mask",
            rel,
            _more("bad frames"),
        )
        if tuple(doc.size) != (cam.height, cam.width):
            out.add(
                f"{rel}:size",
                f"size {list(doc.size)} differs from the camera's [{cam.height}, {cam.width}]",
                "size is [height, width] of the camera",
            )
        beyond = sorted(f for f in doc.frames if f >= m.n_frames)
        out.limited(
            [(f"{rel}:frames.{f}", f"frame {f} is beyond n_frames {m.n_frames}") for f in beyond[:3]],
            len(beyond),
            _HINTS["extra"],
            rel,
            lambda rest: f"{rest} more frames beyond n_frames",
        )


def _check_contact_masks(out: ProblemCollector, root: Path, m: Manifest) -> None:
    head = m.head_camera
    if head not in m.cameras:
        return  # reported with the manifest
    cam = m.cameras[head]
    n = m.n_frames
    objects = m.object_names()
    have: dict[str, NDArray[np.bool_]] = {}
    for i, seg in enumerate(m.segments):
        if seg.kind != "contact" or seg.object not in objects or seg.start >= n:
            continue
        obj = seg.object
        assert obj is not None
        if obj not in have:
            present = np.zeros(n, dtype=bool)
            if cam.mask_format == "png":
                folder = root / schema.mask_frames_dir(head, obj)
                if folder.is_dir() and not folder.is_symlink():
                    present = _scan_frames(folder, n).present
            elif (root / schema.mask_rle_path(head, obj)).is_file():
                doc = _load_rle(None, root, schema.mask_rle_path(head, obj))
                if doc is None:
                    continue  # the unreadable file is reported by _check_mask_files
                frames = np.fromiter((f for f in doc.frames if 0 <= f < n), dtype=np.int64)
                present[frames] = True
            have[obj] = present
        frames_needed = np.arange(seg.start, min(seg.end, n))
        missing = frames_needed[~have[obj][frames_needed]]
        if missing.size == 0:
            continue
        first = int(missing[0])
        where = (
            schema.mask_frame_path(head, obj, first)
            if cam.mask_format == "png"
            else f"{schema.mask_rle_path(head, obj)}:frames.{first}"
        )
        out.add(
            where,
            f"no mask of {obj!r} in head camera {head!r} for {missing.size} of {frames_needed.size} frames "
            f"of contact segments[{i}] (frames {frame_ranges(missing)})",
            "every frame of a contact segment needs a mask of its target object in the head camera",
        )


def check_media_files(out: ProblemCollector, root: Path, m: Manifest, full: bool) -> None:
    """All media checks of a parsed manifest; each camera and folder is checked guarded."""
    n = m.n_frames
    for name, cam in m.cameras.items():
        if cam.rgb == "video":
            out.guard(schema.rgb_video_path(name), _check_video, out, root, name, cam, n, full)
        else:
            rel = schema.rgb_frames_dir(name)
            out.guard(f"{rel}/", _check_frame_folder, out, root, rel, "rgb", cam, n, full)
        if cam.depth:
            rel = schema.depth_dir(name)
            out.guard(f"{rel}/", _check_frame_folder, out, root, rel, "depth", cam, n, full)
        out.guard(f"{schema.masks_dir(name)}/", _check_mask_files, out, root, m, name, cam, full)
    out.guard(f"{schema.masks_dir(m.head_camera)}/", _check_contact_masks, out, root, m)

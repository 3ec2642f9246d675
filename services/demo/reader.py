"""Read a demo bundle: manifest, states, and per-frame RGB / depth / masks.

Unreadable bundles or files raise :class:`BundleError` with located problems,
never a bare ``KeyError`` or pyarrow error. Reading trusts the layout; run
:func:`services.demo.validate.validate_bundle` to check a bundle thoroughly.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from numpy.typing import NDArray
from pydantic import ValidationError

from services.demo import schema
from services.demo.masks import rle_decode
from services.demo.media import MediaError, VideoReader, iter_video, read_png
from services.demo.problems import BundleError, Problem, problems_from_validation_error
from services.demo.schema import CameraInfo, Manifest, MaskRLE
from services.demo.states import StatesError, StatesTable


def read_manifest(root: Path) -> Manifest:
    """Parse ``<root>/manifest.json``; :class:`BundleError` if it is missing, not JSON, or off-schema."""
    path = root / schema.MANIFEST
    if not root.is_dir():
        raise BundleError(
            [Problem(str(root), "not a directory", "pass the bundle folder (extract archives first)")]
        )
    try:
        raw = json.loads(path.read_bytes())
    except FileNotFoundError as exc:
        raise BundleError(
            [Problem(schema.MANIFEST, "missing", "a bundle needs manifest.json at its root")]
        ) from exc
    except (OSError, ValueError) as exc:
        raise BundleError(
            [Problem(schema.MANIFEST, f"not valid JSON ({exc})", "fix the JSON syntax")]
        ) from exc
    if isinstance(raw, dict) and raw.get("format_version", schema.FORMAT_VERSION) != schema.FORMAT_VERSION:
        raise BundleError([unsupported_version_problem(raw.get("format_version"))])
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        raise BundleError(problems_from_validation_error(exc, schema.MANIFEST)) from exc


def unsupported_version_problem(version: Any) -> Problem:
    return Problem(
        f"{schema.MANIFEST}:format_version",
        f"unsupported format_version {version!r}; this reader understands version {schema.FORMAT_VERSION}",
        f"re-export the bundle as format_version {schema.FORMAT_VERSION} or upgrade WANDA",
    )


class Bundle:
    """An opened bundle. Frames are 0-based indices on the bundle's common clock."""

    def __init__(self, root: Path, manifest: Manifest, states: StatesTable):
        self.root = root
        self.manifest = manifest
        self.states = states
        self._videos: dict[str, VideoReader] = {}
        self._rle: dict[tuple[str, str], MaskRLE | None] = {}

    def __enter__(self) -> Bundle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for reader in self._videos.values():
            reader.close()
        self._videos.clear()

    @property
    def n_frames(self) -> int:
        return self.manifest.n_frames

    def _camera(self, camera: str) -> CameraInfo:
        if camera not in self.manifest.cameras:
            raise BundleError(
                [
                    Problem(
                        schema.MANIFEST,
                        f"no camera {camera!r}",
                        f"use one of {sorted(self.manifest.cameras)}",
                    )
                ]
            )
        return self.manifest.cameras[camera]

    def _check_frame(self, frame: int) -> None:
        if not 0 <= frame < self.manifest.n_frames:
            raise BundleError(
                [
                    Problem(
                        schema.MANIFEST,
                        f"frame {frame} is outside [0, {self.manifest.n_frames})",
                        "ask for an existing frame",
                    )
                ]
            )

    def _read_png(self, relative: str) -> NDArray[Any]:
        try:
            return read_png(self.root / relative)
        except MediaError as exc:
            raise BundleError(
                [Problem(relative, str(exc).split(": ", 1)[-1], "re-export this file")]
            ) from exc

    # ---- RGB -------------------------------------------------------------------
    def rgb(self, camera: str, frame: int) -> NDArray[np.uint8]:
        """RGB frame (``HxWx3`` uint8). Video frames are decoded with seeking and a small cache."""
        cam = self._camera(camera)
        self._check_frame(frame)
        if cam.rgb == "frames":
            return self._rgb_png(camera, cam, frame)
        reader = self._videos.get(camera)
        if reader is None:
            reader = self._videos[camera] = VideoReader(
                self.root / schema.rgb_video_path(camera), self.manifest.fps
            )
        try:
            return reader.frame(frame)
        except MediaError as exc:
            raise BundleError(
                [Problem(schema.rgb_video_path(camera), str(exc).split(": ", 1)[-1], "re-encode the video")]
            ) from exc

    def _rgb_png(self, camera: str, cam: CameraInfo, frame: int) -> NDArray[np.uint8]:
        relative = schema.rgb_frame_path(camera, frame)
        image = self._read_png(relative)
        if image.shape != (cam.height, cam.width, 3) or image.dtype != np.uint8:
            raise BundleError(
                [
                    Problem(
                        relative,
                        f"expected 8-bit RGB {cam.width}x{cam.height}, got {image.dtype} {image.shape}",
                        "re-export this frame",
                    )
                ]
            )
        return image.astype(np.uint8, copy=False)

    def iter_rgb(self, camera: str) -> Iterator[NDArray[np.uint8]]:
        """Every RGB frame of ``camera`` in order (videos are decoded sequentially, once)."""
        cam = self._camera(camera)
        if cam.rgb == "frames":
            for frame in range(self.n_frames):
                yield self._rgb_png(camera, cam, frame)
            return
        relative = schema.rgb_video_path(camera)
        try:
            for i, image in enumerate(iter_video(self.root / relative)):
                if i >= self.n_frames:
                    break
                yield image
        except MediaError as exc:
            raise BundleError(
                [Problem(relative, str(exc).split(": ", 1)[-1], "re-encode the video")]
            ) from exc

    # ---- depth -----------------------------------------------------------------
    def has_depth(self, camera: str) -> bool:
        return self._camera(camera).depth

    def depth_mm(self, camera: str, frame: int) -> NDArray[np.uint16]:
        """Depth along the optical axis (``HxW`` uint16 millimetres, 0 = no reading)."""
        cam = self._camera(camera)
        self._check_frame(frame)
        relative = schema.depth_frame_path(camera, frame)
        if not cam.depth:
            raise BundleError(
                [
                    Problem(
                        f"{schema.MANIFEST}:cameras.{camera}.depth",
                        "this camera has no depth",
                        "check Bundle.has_depth(camera) first",
                    )
                ]
            )
        image = self._read_png(relative)
        if image.shape != (cam.height, cam.width) or image.dtype != np.uint16:
            raise BundleError(
                [
                    Problem(
                        relative,
                        f"expected 16-bit single-channel {cam.width}x{cam.height}, "
                        f"got {image.dtype} {image.shape}",
                        "write depth as uint16 millimetres",
                    )
                ]
            )
        return image.astype(np.uint16, copy=False)

    def depth_m(self, camera: str, frame: int) -> NDArray[np.float32]:
        """Depth along the optical axis (``HxW`` float32 metres, NaN where there is no reading)."""
        mm = self.depth_mm(camera, frame)
        depth = mm.astype(np.float32) * np.float32(schema.DEPTH_UNIT_M)
        depth[mm == 0] = np.nan
        return depth

    # ---- masks -----------------------------------------------------------------
    def _rle_doc(self, camera: str, obj: str) -> MaskRLE | None:
        key = (camera, obj)
        if key not in self._rle:
            relative = schema.mask_rle_path(camera, obj)
            path = self.root / relative
            doc = None
            if path.is_file():
                try:
                    doc = MaskRLE.model_validate_json(path.read_bytes())
                except (OSError, ValidationError, ValueError) as exc:
                    raise BundleError(
                        [
                            Problem(
                                relative,
                                f"unreadable RLE masks ({exc})",
                                'rewrite it as {"size": [h, w], "frames": {...}}',
                            )
                        ]
                    ) from exc
            self._rle[key] = doc
        return self._rle[key]

    def has_mask(self, camera: str, obj: str, frame: int) -> bool:
        cam = self._camera(camera)
        if cam.mask_format == "rle":
            doc = self._rle_doc(camera, obj)
            return doc is not None and frame in doc.frames
        return (self.root / schema.mask_frame_path(camera, obj, frame)).is_file()

    def mask(self, camera: str, obj: str, frame: int) -> NDArray[np.bool_] | None:
        """Mask of ``obj`` (``HxW`` bool, True = object) or ``None`` if that frame has none."""
        cam = self._camera(camera)
        self._check_frame(frame)
        if cam.mask_format == "rle":
            doc = self._rle_doc(camera, obj)
            if doc is None or frame not in doc.frames:
                return None
            h, w = doc.size
            if (h, w) != (cam.height, cam.width):
                raise BundleError(
                    [
                        Problem(
                            schema.mask_rle_path(camera, obj),
                            f"size {[h, w]} differs from the camera's {[cam.height, cam.width]}",
                            "re-encode the masks",
                        )
                    ]
                )
            try:
                return rle_decode(doc.frames[frame], h, w)
            except ValueError as exc:
                raise BundleError(
                    [
                        Problem(
                            f"{schema.mask_rle_path(camera, obj)}:frames.{frame}",
                            str(exc),
                            "re-encode the mask",
                        )
                    ]
                ) from exc
        relative = schema.mask_frame_path(camera, obj, frame)
        if not (self.root / relative).is_file():
            return None
        image = self._read_png(relative)
        if image.shape[:2] != (cam.height, cam.width):
            raise BundleError(
                [
                    Problem(
                        relative,
                        f"size {image.shape[1]}x{image.shape[0]} differs from the "
                        f"camera's {cam.width}x{cam.height}",
                        "re-export this mask",
                    )
                ]
            )
        return np.asarray(image > 0 if image.ndim == 2 else np.any(image > 0, axis=2), dtype=bool)


def read_states(root: Path, manifest: Manifest) -> StatesTable:
    """``states.parquet`` as a :class:`StatesTable` in the manifest's joint and arm order."""
    try:
        table = pq.read_table(root / schema.STATES)
        return StatesTable.from_arrow(table, manifest.joint_names, manifest.arms)
    except FileNotFoundError as exc:
        raise BundleError([Problem(schema.STATES, "missing", "a bundle needs states.parquet")]) from exc
    except StatesError as exc:
        raise BundleError(
            [Problem(schema.STATES, str(exc), "rewrite states.parquet with the documented columns")]
        ) from exc
    except Exception as exc:  # pyarrow raises several unrelated types for damaged files
        raise BundleError(
            [
                Problem(
                    schema.STATES,
                    f"unreadable parquet ({type(exc).__name__}: {exc})",
                    "rewrite states.parquet",
                )
            ]
        ) from exc


def open_bundle(path: Path) -> Bundle:
    """Open the bundle folder at ``path`` (manifest and states are read now, images on demand)."""
    root = Path(path)
    manifest = read_manifest(root)
    states = read_states(root, manifest)
    if states.n_frames != manifest.n_frames:
        raise BundleError(
            [
                Problem(
                    schema.STATES,
                    f"has {states.n_frames} rows, manifest.n_frames is {manifest.n_frames}",
                    "write one row per frame",
                )
            ]
        )
    return Bundle(root, manifest, states)


def _size_on_disk(root: Path) -> int:
    total = 0
    for p in root.rglob("*"):
        try:
            if p.is_file() and not p.is_symlink():
                total += p.stat().st_size
        except OSError:
            continue
    return total


def bundle_info(path: Path) -> dict[str, Any]:
    """A JSON-able summary of a bundle (what ``wanda demo info`` prints).

    Raises :class:`BundleError` if the manifest is unreadable.
    """
    root = Path(path)
    m = read_manifest(root)
    try:
        rows: int | None = pq.ParquetFile(root / schema.STATES).metadata.num_rows
    except Exception:  # summary only; validate_bundle reports why
        rows = None
    return {
        "path": str(root),
        "format_version": m.format_version,
        "robot": m.robot_id,
        "task": m.task_instruction,
        "fps": m.fps,
        "n_frames": m.n_frames,
        "duration_s": round(m.n_frames / m.fps, 6),
        "states_rows": rows,
        "joints": len(m.joint_names),
        "arms": m.arms,
        "head_camera": m.head_camera,
        "cameras": {
            name: {
                "resolution": [cam.width, cam.height],
                "rgb": cam.rgb,
                "depth": cam.depth,
                "mask_format": cam.mask_format,
                "mount_frame": cam.mount.frame,
            }
            for name, cam in m.cameras.items()
        },
        "objects": m.object_names(),
        "segments": [
            {
                "kind": s.kind,
                "start": s.start,
                "end": s.end,
                "arms": s.arms,
                "object": s.object,
                "label": s.label,
            }
            for s in m.segments
        ],
        "size_bytes": _size_on_disk(root),
    }

"""Write a demo bundle atomically.

Everything goes into a sibling temp folder ``<out_dir>.partial-<random>``;
:meth:`BundleWriter.close` checks completeness, writes ``manifest.json`` last
and renames the folder onto ``out_dir``. A crash (or :meth:`BundleWriter.abort`)
never leaves a half-written bundle at ``out_dir``.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from services.demo import schema
from services.demo.masks import rle_encode
from services.demo.media import MediaError, VideoEncoder, write_png
from services.demo.schema import CameraInfo, Manifest
from services.demo.states import StatesTable


class BundleWriteError(ValueError):
    """The data handed to :class:`BundleWriter` does not fit its manifest (the bundle is not written)."""


class BundleWriter:
    """Writes one bundle for ``manifest``: RGB, depth, masks per camera and the states table.

    Images are row-major arrays in the camera's resolution (``manifest.cameras[cam]``):
    RGB ``HxWx3`` uint8 in RGB order, depth ``HxW`` uint16 millimetres (0 = no reading),
    masks ``HxW`` bool. Use as a context manager (an exception aborts) or call
    :meth:`close` / :meth:`abort` explicitly.
    """

    def __init__(self, out_dir: Path, manifest: Manifest, *, overwrite: bool = False):
        self.out_dir = Path(out_dir)
        self.manifest = manifest
        self.overwrite = overwrite
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise FileExistsError(f"{self.out_dir} exists and is not a directory")
        if self.out_dir.is_dir() and any(self.out_dir.iterdir()) and not overwrite:
            raise FileExistsError(
                f"{self.out_dir} exists and is not empty; pass overwrite=True to replace it"
            )
        if manifest.head_camera not in manifest.cameras:
            raise BundleWriteError(
                f"head_camera {manifest.head_camera!r} is not one of {sorted(manifest.cameras)}"
            )
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_dir = self.out_dir.with_name(f"{self.out_dir.name}.partial-{secrets.token_hex(4)}")
        self.tmp_dir.mkdir()
        self._closed = False
        self._encoders: dict[str, VideoEncoder] = {}
        self._rgb_written: dict[str, set[int]] = {c: set() for c in manifest.cameras}
        self._depth_written: dict[str, set[int]] = {c: set() for c in manifest.cameras}
        self._rle: dict[tuple[str, str], dict[int, list[int]]] = {}
        self._states_written = False

    # ---- context manager -------------------------------------------------
    def __enter__(self) -> BundleWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._closed:
            self.close()

    # ---- helpers -------------------------------------------------------------
    def _camera(self, camera: str) -> CameraInfo:
        self._check_open()
        if camera not in self.manifest.cameras:
            raise BundleWriteError(
                f"unknown camera {camera!r}; the manifest has {sorted(self.manifest.cameras)}"
            )
        return self.manifest.cameras[camera]

    def _check_open(self) -> None:
        if self._closed:
            raise BundleWriteError("the writer is closed")

    def _check_frame(self, frame_index: int) -> None:
        if not 0 <= frame_index < self.manifest.n_frames:
            raise BundleWriteError(f"frame {frame_index} is outside [0, {self.manifest.n_frames})")

    def _path(self, relative: str) -> Path:
        path = self.tmp_dir / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    @staticmethod
    def _check_image(
        what: str, image: NDArray[np.generic], cam: CameraInfo, dtype: type, channels: int
    ) -> None:
        shape = (cam.height, cam.width) if channels == 1 else (cam.height, cam.width, channels)
        if image.shape != shape or image.dtype != dtype:
            raise BundleWriteError(
                f"{what}: expected {np.dtype(dtype).name} array of shape {shape}, "
                f"got {image.dtype} {image.shape}"
            )

    # ---- images --------------------------------------------------------------
    def write_rgb(self, camera: str, frame_index: int, rgb: NDArray[np.uint8]) -> None:
        """RGB frame (``HxWx3`` uint8, RGB order). For video cameras frames must come in order 0, 1, 2, ..."""
        cam = self._camera(camera)
        self._check_frame(frame_index)
        self._check_image(f"camera {camera} rgb frame {frame_index}", rgb, cam, np.uint8, 3)
        if cam.rgb == "video":
            enc = self._encoders.get(camera)
            if enc is None:
                try:
                    enc = VideoEncoder(
                        self._path(schema.rgb_video_path(camera)), cam.width, cam.height, self.manifest.fps
                    )
                except MediaError as exc:
                    raise BundleWriteError(
                        f"camera {camera}: {exc}; use rgb: frames for this camera"
                    ) from exc
                self._encoders[camera] = enc
            if frame_index != enc.n_frames:
                raise BundleWriteError(
                    f"camera {camera}: video frames must arrive in order; expected frame {enc.n_frames}, "
                    f"got {frame_index}"
                )
            enc.add(rgb)
        else:
            write_png(self._path(schema.rgb_frame_path(camera, frame_index)), rgb)
        self._rgb_written[camera].add(frame_index)

    def write_depth(self, camera: str, frame_index: int, depth_mm: NDArray[np.uint16]) -> None:
        """Depth frame along the optical axis (``HxW`` uint16 millimetres, 0 = no reading) as 16-bit PNG."""
        cam = self._camera(camera)
        if not cam.depth:
            raise BundleWriteError(f"camera {camera} is declared without depth (depth: false)")
        self._check_frame(frame_index)
        self._check_image(f"camera {camera} depth frame {frame_index}", depth_mm, cam, np.uint16, 1)
        write_png(self._path(schema.depth_frame_path(camera, frame_index)), depth_mm)
        self._depth_written[camera].add(frame_index)

    def write_mask(self, camera: str, object_name: str, frame_index: int, mask: NDArray[np.bool_]) -> None:
        """Mask of ``object_name`` (``HxW`` bool, True = object) stored per the camera's ``mask_format``."""
        cam = self._camera(camera)
        self._check_frame(frame_index)
        if object_name not in self.manifest.object_names():
            raise BundleWriteError(
                f"unknown object {object_name!r}; the manifest has {self.manifest.object_names()}"
            )
        self._check_image(f"camera {camera} mask {object_name} frame {frame_index}", mask, cam, np.bool_, 1)
        if cam.mask_format == "rle":
            self._rle.setdefault((camera, object_name), {})[frame_index] = rle_encode(mask)
        else:
            path = self._path(schema.mask_frame_path(camera, object_name, frame_index))
            write_png(path, mask.astype(np.uint8) * 255)

    def write_states(self, states: StatesTable) -> None:
        """The per-frame robot state; its joints and grippers must be the manifest's (any order: they
        are written in manifest order) and it must have ``n_frames`` rows."""
        self._check_open()
        m = self.manifest
        if sorted(states.joint_names) != sorted(m.joint_names):
            raise BundleWriteError(
                f"states joints {states.joint_names} must be manifest.joint_names {m.joint_names}"
            )
        if sorted(states.arms) != sorted(m.arms):
            raise BundleWriteError(f"states grippers {states.arms} must be manifest.arms {m.arms}")
        if states.n_frames != m.n_frames:
            raise BundleWriteError(f"states has {states.n_frames} frames, manifest.n_frames is {m.n_frames}")
        order = [states.joint_names.index(name) for name in m.joint_names]
        ordered = StatesTable(
            joint_names=list(m.joint_names),
            timestamps=states.timestamps,
            base=states.base,
            joints=states.joints[:, order],
            grippers={arm: states.grippers[arm] for arm in m.arms},
        )
        ordered.write_parquet(self._path(schema.STATES))
        self._states_written = True

    # ---- finish --------------------------------------------------------------
    def _missing(self) -> list[str]:
        n = self.manifest.n_frames
        missing = [] if self._states_written else ["states (write_states was never called)"]
        for name, cam in self.manifest.cameras.items():
            if len(self._rgb_written[name]) != n:
                missing.append(f"camera {name}: {n - len(self._rgb_written[name])} of {n} rgb frames")
            if cam.depth and len(self._depth_written[name]) != n:
                missing.append(f"camera {name}: {n - len(self._depth_written[name])} of {n} depth frames")
        return missing

    def close(self) -> Path:
        """Finish the files, write ``manifest.json`` last and move the bundle to ``out_dir``; returns it.

        Raises :class:`BundleWriteError` (after aborting) if frames or states are missing.
        """
        self._check_open()
        try:
            for enc in self._encoders.values():
                enc.close()
            self._encoders.clear()
            missing = self._missing()
            if missing:
                raise BundleWriteError("incomplete bundle, missing " + "; ".join(missing))
            for (camera, obj), frames in self._rle.items():
                cam = self.manifest.cameras[camera]
                doc = {
                    "size": [cam.height, cam.width],
                    "frames": {str(k): v for k, v in sorted(frames.items())},
                }
                self._path(schema.mask_rle_path(camera, obj)).write_text(
                    json.dumps(doc, separators=(",", ":"))
                )
            manifest_path = self._path(schema.MANIFEST)
            with open(manifest_path, "w") as f:
                f.write(self.manifest.model_dump_json(indent=2))
                f.flush()
                os.fsync(f.fileno())
            self._commit()
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.out_dir

    def _commit(self) -> None:
        old: Path | None = None
        if self.out_dir.is_dir():
            if any(self.out_dir.iterdir()):
                if not self.overwrite:
                    raise FileExistsError(f"{self.out_dir} appeared while writing; not overwriting it")
                old = self.out_dir.with_name(f"{self.out_dir.name}.old-{secrets.token_hex(4)}")
                os.rename(self.out_dir, old)
            else:
                self.out_dir.rmdir()
        os.rename(self.tmp_dir, self.out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        """Discard everything written so far; ``out_dir`` is left as it was."""
        for enc in self._encoders.values():
            with contextlib.suppress(Exception):
                enc.close()
        self._encoders.clear()
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        self._closed = True

"""Image and video I/O for bundles: PNG through OpenCV, H.264 MP4 through PyAV.

Arrays are row-major ``HxW`` (grey, depth, masks) or ``HxWx3`` RGB (not OpenCV's BGR:
the conversion happens here and nowhere else).
"""

from __future__ import annotations

import collections
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
from numpy.typing import NDArray

PNG_COMPRESSION = 1  # zlib level: bundles are written once per demo and speed matters more than size
Image = NDArray[Any]
RGBImage = NDArray[np.uint8]


class MediaError(ValueError):
    """An image or video file is missing, unreadable or of the wrong kind."""


# ---- PNG ---------------------------------------------------------------------


def write_png(path: Path, image: Image) -> None:
    """Write an 8/16-bit grey or 8-bit RGB (``HxWx3``, RGB order) image as PNG."""
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    )
    if not ok:
        raise MediaError(f"{path}: PNG encoding failed for array {image.shape} {image.dtype}")
    path.write_bytes(buf.tobytes())


def read_png(path: Path) -> Image:
    """Decode a PNG unchanged (bit depth and channels preserved); colour images come back in RGB order."""
    try:
        data = np.frombuffer(path.read_bytes(), dtype=np.uint8)
    except OSError as exc:
        raise MediaError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise MediaError(f"{path}: not a decodable image")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    return np.asarray(image)


# ---- video -------------------------------------------------------------------


def _rgb(frame: av.VideoFrame) -> RGBImage:
    return np.asarray(frame.to_ndarray(format="rgb24"), dtype=np.uint8)


def fps_fraction(fps: float) -> Fraction:
    """The frame rate as an exact fraction (29.97 -> 30000/1001)."""
    return Fraction(fps).limit_denominator(1001)


class VideoEncoder:
    """H.264 (libx264, yuv420p) MP4 writer; frames are RGB ``HxWx3`` uint8 at a constant rate."""

    def __init__(
        self, path: Path, width: int, height: int, fps: float, crf: int = 18, preset: str = "veryfast"
    ):
        if width % 2 or height % 2:
            raise MediaError(f"{path}: H.264 yuv420p needs even width and height, got {width}x{height}")
        self.path = path
        self.width = width
        self.height = height
        self.n_frames = 0
        rate = fps_fraction(fps)
        self._container = av.open(str(path), mode="w")
        self._stream = self._container.add_stream("libx264", rate=rate)
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = "yuv420p"
        self._stream.time_base = 1 / rate
        self._stream.options = {"crf": str(crf), "preset": preset}

    def add(self, rgb: RGBImage) -> None:
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise MediaError(
                f"{self.path}: frame must be uint8 ({self.height}, {self.width}, 3), "
                f"got {rgb.dtype} {rgb.shape}"
            )
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.n_frames
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.n_frames += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


@dataclass(frozen=True)
class VideoProbe:
    width: int
    height: int
    n_frames: int
    codec: str


def probe_video(path: Path) -> VideoProbe:
    """Resolution, codec and frame count (counted by demuxing packets, no decoding)."""
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise MediaError(f"{path}: no video stream")
            stream = container.streams.video[0]
            n = sum(1 for packet in container.demux(stream) if packet.size)
            ctx = stream.codec_context
            return VideoProbe(int(ctx.width), int(ctx.height), n, str(ctx.name))
    except MediaError:
        raise
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise MediaError(f"{path}: unreadable video ({exc})") from exc


def iter_video(path: Path) -> Generator[RGBImage, None, None]:
    """Decode every frame in order as RGB uint8."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                yield _rgb(frame)
    except (av.FFmpegError, OSError, ValueError, IndexError) as exc:
        raise MediaError(f"{path}: unreadable video ({exc})") from exc


def iter_video_timed(path: Path, start_s: float = 0.0) -> Generator[tuple[float, RGBImage], None, None]:
    """Decode frames in order as ``(presentation time in s from the stream start, RGB uint8)``,
    beginning at the keyframe at or before ``start_s`` (frames before ``start_s`` may be yielded)."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            start = stream.start_time or 0
            tb = stream.time_base
            if start_s > 0 and tb is not None:
                container.seek(start + int(start_s / tb), stream=stream, backward=True, any_frame=False)
            for i, frame in enumerate(container.decode(stream)):
                if frame.pts is None or tb is None:
                    t = i / float(stream.average_rate or 1)
                else:
                    t = float((frame.pts - start) * tb)
                yield t, _rgb(frame)
    except (av.FFmpegError, OSError, ValueError, IndexError) as exc:
        raise MediaError(f"{path}: unreadable video ({exc})") from exc


def decode_last_frame(path: Path) -> RGBImage:
    """The last frame, decoded after seeking to the keyframe before the last packet."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            last_pts = None
            for packet in container.demux(stream):
                if packet.size and packet.pts is not None:
                    last_pts = packet.pts if last_pts is None else max(last_pts, packet.pts)
            if last_pts is None:
                raise MediaError(f"{path}: no video packets")
            container.seek(last_pts, stream=stream, backward=True, any_frame=False)
            last = None
            for frame in container.decode(stream):
                last = frame
            if last is None:
                raise MediaError(f"{path}: the last frame does not decode")
            return _rgb(last)
    except MediaError:
        raise
    except (av.FFmpegError, OSError, ValueError, IndexError) as exc:
        raise MediaError(f"{path}: unreadable video ({exc})") from exc


class VideoReader:
    """Random access to the frames of one video: sequential reads decode forward, a jump
    backwards (or far ahead) seeks to the previous keyframe; the last few frames are cached."""

    _FORWARD_DECODE_LIMIT = 60  # frames; beyond this a seek is cheaper than decoding forward

    def __init__(self, path: Path, fps: float, cache_size: int = 8):
        self.path = path
        self.fps = fps
        self._cache: collections.OrderedDict[int, RGBImage] = collections.OrderedDict()
        self._cache_size = cache_size
        self._container: Any = None
        self._frames: Iterator[Any] | None = None
        self._next = 0  # index of the next frame the decoder will yield
        self._seekable = True

    def _open(self) -> None:
        self.close()
        try:
            self._container = av.open(str(self.path))
            self._stream = self._container.streams.video[0]
        except (av.FFmpegError, OSError, ValueError, IndexError) as exc:
            raise MediaError(f"{self.path}: unreadable video ({exc})") from exc
        self._start = self._stream.start_time or 0
        self._frames = iter(self._container.decode(self._stream))
        self._next = 0

    def _seek(self, index: int) -> None:
        if self._container is None:
            self._open()
        assert self._stream.time_base is not None
        target = self._start + int(index / self.fps / self._stream.time_base)
        self._container.seek(target, stream=self._stream, backward=True, any_frame=False)
        self._frames = iter(self._container.decode(self._stream))
        self._next = -1  # unknown until the first decoded frame tells its timestamp

    def _restart_without_seeking(self, index: int) -> RGBImage:
        self._seekable = False
        self._open()
        return self.frame(index)

    def frame(self, index: int) -> RGBImage:
        """Frame ``index`` (0-based, in presentation order) as RGB uint8."""
        if index in self._cache:
            return self._cache[index]
        if index < 0:
            raise MediaError(f"{self.path}: has no frame {index}")
        behind = self._frames is None or self._next < 0 or index < self._next
        far = index > self._next + self._FORWARD_DECODE_LIMIT
        if behind or (far and self._seekable):
            if self._seekable and index > 0 and self._stream_time_base_known():
                self._seek(index)
            else:
                self._open()
        assert self._frames is not None
        try:
            for frame in self._frames:
                if frame.pts is None:
                    if self._next < 0:
                        return self._restart_without_seeking(index)
                    i = self._next
                else:
                    i = int(round(float((frame.pts - self._start) * self._stream.time_base) * self.fps))
                if self._next < 0 and i > index:  # the seek overshot the target
                    return self._restart_without_seeking(index)
                self._next = i + 1
                if i >= index - self._cache_size:
                    self._remember(i, _rgb(frame))
                if i >= index:
                    break
        except (av.FFmpegError, OSError, ValueError) as exc:
            self.close()
            raise MediaError(f"{self.path}: frame {index} does not decode ({exc})") from exc
        if index not in self._cache:
            raise MediaError(f"{self.path}: has no frame {index}")
        return self._cache[index]

    def _stream_time_base_known(self) -> bool:
        if self._container is None:
            self._open()
        return self._stream.time_base is not None

    def _remember(self, index: int, rgb: RGBImage) -> None:
        self._cache[index] = rgb
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container = None
        self._frames = None

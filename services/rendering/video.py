"""Videos of rendered trajectories: camera and depth writers, chunk concatenation, previews.

Render shards each write frames ``[a, b)`` of a trajectory, one file per camera (and per depth stream);
:func:`concat_videos` joins a trajectory's chunks by copying packets, so joining costs no encode time and
loses nothing. Chunks join only if they were encoded alike (same codec, size, pixel format, rate and codec
headers), which the writers here guarantee for equal arguments.

Streams
-------
* Camera RGB (:class:`CameraVideoWriter`): H.264 (libx264) or AV1 (libsvtav1), yuv420p in MP4. 4:2:0
  chroma needs even widths and heights (all of the paper's resolutions are even). The RGB <-> YUV matrix
  is swscale's default (BT.601, limited range, untagged) on writing and on reading
  (:func:`services.demo.media.iter_video`), as for :class:`services.demo.media.VideoEncoder`.
* Depth (:class:`DepthVideoWriter`): uint16 millimetres, 0 = no reading, FFV1 ``gray16le`` in Matroska:
  lossless (decoded values equal the written ones exactly) and every frame a keyframe, so a reader can seek
  to any frame.

Arrays are row-major: RGB ``HxWx3`` uint8 (RGB order, not OpenCV's BGR) and depth ``HxW`` uint16. Timestamps
are constant-rate: frame ``i`` of a video is presented at ``i / fps`` seconds.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import av
import cv2
import numpy as np
from numpy.typing import NDArray

from services.demo.media import MediaError, RGBImage, VideoProbe, fps_fraction, iter_video, probe_video

CodecName = Literal["h264", "av1"]
DepthImage = NDArray[np.uint16]

DEPTH_PIXEL_FORMAT = "gray16le"


@dataclass(frozen=True)
class VideoCodec:
    """How one of the spec's camera codecs is encoded (``RenderSpec.codec``)."""

    encoder: str  # FFmpeg encoder
    pix_fmt: str
    crf: int  # default constant rate factor: lower = better quality, bigger files
    crf_max: int
    preset: str  # default speed preset


CAMERA_CODECS: dict[str, VideoCodec] = {
    # crf 18 and veryfast as media.VideoEncoder: visually lossless at ~1 ms per 224x224 frame.
    "h264": VideoCodec("libx264", "yuv420p", crf=18, crf_max=51, preset="veryfast"),
    # SVT-AV1 presets run 0 (slowest) to 13; 10 and up warn of visual artifacts outside automation use,
    # 8 does not and (measured) is ~25 % slower than 10 at 1280x800 for ~10 % smaller files.
    # crf 30 is LeRobot's AV1 default.
    "av1": VideoCodec("libsvtav1", "yuv420p", crf=30, crf_max=63, preset="8"),
}

# Muxers stamp random UIDs and dates (Matroska's SegmentUID and DateUTC) unless bitexact: with it the same
# frames always give the same bytes, so a re-run shard rewrites an object with identical content.
_BITEXACT = {"fflags": "+bitexact"}

# FFV1 version 3 with slices: the slices are encoded in parallel threads; g=1 makes every frame a keyframe
# (seekable, and a chunk boundary never needs an earlier frame's range-coder state).
_FFV1_OPTIONS = {"level": "3", "slices": "4", "slicecrc": "1", "g": "1"}


def _check_size(path: Path, width: int, height: int, even: bool) -> None:
    if width <= 0 or height <= 0:
        raise MediaError(f"{path}: video size must be positive, got {width}x{height}")
    if even and (width % 2 or height % 2):
        raise MediaError(
            f"{path}: 4:2:0 video (yuv420p) needs an even width and height, got {width}x{height}; "
            "render at an even size or crop/pad the frames by one pixel"
        )


class _VideoWriter:
    """One constant-rate video stream in its own container; frames are checked, converted and encoded."""

    def __init__(
        self,
        path: Path,
        width: int,
        height: int,
        fps: float,
        *,
        encoder: str,
        pix_fmt: str,
        frame_format: str,
        frame_shape: tuple[int, ...],
        frame_dtype: type[np.generic],
        options: dict[str, str],
    ):
        self.path = Path(path)
        if not fps > 0:
            raise MediaError(f"{self.path}: fps must be positive, got {fps}")
        self.width = width
        self.height = height
        self.fps = fps
        self.n_frames = 0
        self._frame_format = frame_format
        self._frame_shape = frame_shape
        self._frame_dtype = np.dtype(frame_dtype)
        rate = fps_fraction(fps)
        try:
            self._container = av.open(str(self.path), mode="w", container_options=_BITEXACT)
        except (av.FFmpegError, OSError, ValueError) as exc:
            raise MediaError(f"{self.path}: cannot create video ({exc})") from exc
        self._open = True
        try:
            stream = self._container.add_stream(encoder, rate=rate)
            assert isinstance(stream, av.VideoStream)  # every encoder named here is a video encoder
            stream.width = width
            stream.height = height
            stream.pix_fmt = pix_fmt
            stream.time_base = 1 / rate
            stream.options = {k: v for k, v in options.items()}  # a dict[str, object], as PyAV types it
        except (av.FFmpegError, ValueError) as exc:
            self.abort()
            raise MediaError(f"{self.path}: cannot set up the {encoder} encoder ({exc})") from exc
        self._stream = stream

    def add(self, image: NDArray[Any]) -> None:
        """Encode the next frame (frame ``n_frames``, presented at ``n_frames / fps`` s)."""
        if not self._open:
            raise MediaError(f"{self.path}: writer is closed")
        if image.shape != self._frame_shape or image.dtype != self._frame_dtype:
            raise MediaError(
                f"{self.path}: frame must be {self._frame_dtype} {self._frame_shape}, "
                f"got {image.dtype} {image.shape}"
            )
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format=self._frame_format)
        if self._frame_format != self._stream.pix_fmt:
            # converted here, not inside the encoder: the encoder's own conversion gave different bytes for
            # the same frames from one encode to the next (a re-run shard must write what it wrote before)
            frame = frame.reformat(format=self._stream.pix_fmt)
        frame.pts = self.n_frames
        try:  # the encoder opens, and checks its options (crf, preset), at the first frame
            self._container.mux(self._stream.encode(frame))
        except av.FFmpegError as exc:
            raise MediaError(f"{self.path}: encoding frame {self.n_frames} failed ({exc})") from exc
        self.n_frames += 1

    def add_many(self, images: Iterable[NDArray[Any]]) -> None:
        """Encode frames in order (an ``(N, ...)`` array or any iterable of frames)."""
        for image in images:
            self.add(image)

    def close(self) -> None:
        """Flush the encoder and finish the file; closing twice is harmless."""
        if not self._open:
            return
        self._open = False
        try:
            self._container.mux(self._stream.encode(None))
        finally:
            self._container.close()

    def abort(self) -> None:
        """Close without flushing and delete the file: no half-written video is left for a retry to trust."""
        if self._open:
            self._open = False
            # The file is deleted next: an error writing its trailer does not matter.
            with contextlib.suppress(av.FFmpegError, OSError, ValueError):
                self._container.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> _VideoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class CameraVideoWriter(_VideoWriter):
    """RGB ``HxWx3`` uint8 frames at a constant rate -> H.264 or AV1 (yuv420p) MP4.

    ``codec`` is ``RenderSpec.codec``; ``crf`` and ``preset`` default to :data:`CAMERA_CODECS`;
    ``keyframe_interval`` (frames; None = the encoder's default) trades file size for faster random access
    (LeRobot's AV1 videos use 2). Used as a context manager, the file is finished on success and deleted
    if the block raises.
    """

    def __init__(
        self,
        path: Path,
        width: int,
        height: int,
        fps: float,
        codec: CodecName = "h264",
        crf: int | None = None,
        preset: str | None = None,
        keyframe_interval: int | None = None,
    ):
        if codec not in CAMERA_CODECS:
            raise MediaError(f"{path}: unknown camera codec {codec!r}; use one of {sorted(CAMERA_CODECS)}")
        spec = CAMERA_CODECS[codec]
        crf = spec.crf if crf is None else crf
        if not 0 <= crf <= spec.crf_max:
            raise MediaError(f"{path}: {codec} crf must lie in [0, {spec.crf_max}], got {crf}")
        if keyframe_interval is not None and keyframe_interval < 1:
            raise MediaError(f"{path}: keyframe_interval must be >= 1, got {keyframe_interval}")
        _check_size(Path(path), width, height, even=True)
        options = {"crf": str(crf), "preset": spec.preset if preset is None else preset}
        if keyframe_interval is not None:
            options["g"] = str(keyframe_interval)
        if codec == "h264":
            # a re-run shard should write the bytes it wrote before: encoding the same wrist frames one file
            # after another gave three files, with one thread and the conversion done before the encoder
            # (add) one; a job's render and its re-run still differ (tests/test_shard_determinism.py).
            # At policy sizes (224 px) a thread encodes a frame in about a millisecond
            options["threads"] = "1"
        if codec == "av1":
            # SVT-AV1 prints a banner and its configuration (~20 lines) to stderr per encoder, read from
            # SVT_LOG once per process at the first encoder; 1 = errors only. A user's own setting wins.
            os.environ.setdefault("SVT_LOG", "1")
        self.codec = codec
        super().__init__(
            path,
            width,
            height,
            fps,
            encoder=spec.encoder,
            pix_fmt=spec.pix_fmt,
            frame_format="rgb24",
            frame_shape=(height, width, 3),
            frame_dtype=np.uint8,
            options=options,
        )

    def __enter__(self) -> CameraVideoWriter:
        return self


class DepthVideoWriter(_VideoWriter):
    """Depth ``HxW`` uint16 millimetres (0 = no reading) at a constant rate -> lossless FFV1 in Matroska.

    Use a ``.mkv`` path. :func:`read_depth_video` returns exactly the values written. Any size is allowed
    (FFV1 gray16le has no chroma subsampling). Rendered depth in metres becomes millimetres with
    :func:`services.rendering.trajectory_render.depth_to_mm`.
    """

    def __init__(self, path: Path, width: int, height: int, fps: float):
        if Path(path).suffix.lower() != ".mkv":
            raise MediaError(f"{path}: depth videos are FFV1 in Matroska; give the path a .mkv suffix")
        _check_size(Path(path), width, height, even=False)
        super().__init__(
            path,
            width,
            height,
            fps,
            encoder="ffv1",
            pix_fmt=DEPTH_PIXEL_FORMAT,
            frame_format=DEPTH_PIXEL_FORMAT,
            frame_shape=(height, width),
            frame_dtype=np.uint16,
            options=dict(_FFV1_OPTIONS),
        )

    def __enter__(self) -> DepthVideoWriter:
        return self


def iter_depth_video(path: Path) -> Iterator[DepthImage]:
    """Decode a depth video frame by frame as ``HxW`` uint16 millimetres."""
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise MediaError(f"{path}: no video stream")
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                if frame.format.name != DEPTH_PIXEL_FORMAT:
                    raise MediaError(
                        f"{path}: not a depth video (pixel format {frame.format.name}, expected "
                        f"{DEPTH_PIXEL_FORMAT}); write depth with DepthVideoWriter"
                    )
                yield np.asarray(frame.to_ndarray(), dtype=np.uint16)
    except MediaError:
        raise
    except (av.FFmpegError, OSError, ValueError, IndexError) as exc:
        raise MediaError(f"{path}: unreadable depth video ({exc})") from exc


def read_depth_video(path: Path) -> NDArray[np.uint16]:
    """All frames of a depth video as ``(N, H, W)`` uint16 millimetres (0 = no reading)."""
    frames = list(iter_depth_video(path))
    if frames:
        return np.stack(frames)
    try:
        with av.open(str(path)) as container:
            ctx = container.streams.video[0].codec_context
            return np.zeros((0, int(ctx.height), int(ctx.width)), dtype=np.uint16)
    except (av.FFmpegError, OSError, ValueError, IndexError) as exc:
        raise MediaError(f"{path}: unreadable depth video ({exc})") from exc


# ---- concatenation -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _StreamSignature:
    """What two chunks must share for their packets to form one valid stream."""

    codec: str
    width: int
    height: int
    pix_fmt: str
    fps: Fraction
    extradata: bytes  # codec headers (H.264 SPS/PPS, AV1 sequence header, FFV1 configuration)


def _signature(path: Path, stream: Any) -> _StreamSignature:
    ctx = stream.codec_context
    rate = stream.average_rate or stream.guessed_rate
    if not rate:
        raise MediaError(f"{path}: video stream has no frame rate; chunks must be constant-rate videos")
    return _StreamSignature(
        codec=str(ctx.name),
        width=int(ctx.width),
        height=int(ctx.height),
        pix_fmt=str(ctx.pix_fmt),
        fps=Fraction(rate),
        extradata=bytes(ctx.extradata or b""),
    )


def _describe_mismatch(a: _StreamSignature, b: _StreamSignature) -> str:
    parts = []
    for f in fields(_StreamSignature):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if va != vb:
            if f.name == "extradata":
                parts.append("codec headers differ (encoded with different settings, e.g. crf or preset)")
            else:
                parts.append(f"{f.name} {va} vs {vb}")
    return "; ".join(parts)


@dataclass(frozen=True)
class _Chunk:
    path: Path
    signature: _StreamSignature
    reorder_delay_s: Fraction  # presentation start minus first decode timestamp (B-frame reordering)


def _open_chunk(path: Path) -> Any:
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise MediaError(f"{path}: unreadable video chunk ({exc})") from exc
    if not container.streams.video:
        container.close()
        raise MediaError(f"{path}: no video stream")
    if container.streams.video[0].time_base is None:
        container.close()
        raise MediaError(f"{path}: video stream has no time base")
    return container


def _inspect_chunk(path: Path) -> _Chunk:
    with _open_chunk(path) as container:
        stream = container.streams.video[0]
        signature = _signature(path, stream)
        try:
            first = next((p for p in container.demux(stream) if p.size), None)
        except (av.FFmpegError, OSError, ValueError) as exc:
            raise MediaError(f"{path}: unreadable video chunk ({exc})") from exc
        if first is None:
            raise MediaError(f"{path}: video chunk has no frames")
        if first.dts is None:
            raise MediaError(f"{path}: packet without decode timestamp; cannot shift it")
        delay = Fraction((stream.start_time or 0) - first.dts) * stream.time_base
        return _Chunk(path, signature, delay)


def concat_videos(chunks: Sequence[Path], out: Path) -> VideoProbe:
    """Join the chunk videos (consecutive frame ranges of one stream, in order) into ``out``, copying packets.

    No re-encoding: packets are muxed unchanged except for their timestamps. Presentation times are shifted
    so chunk ``k`` starts at ``(frames in chunks 0..k-1) / fps`` seconds; decode times are shifted by the same
    amount and, where a chunk reorders fewer frames than another (x264 uses no B-frames in a chunk of one or
    two frames), moved earlier by the difference, which keeps them increasing across chunk boundaries and
    never later than presentation. Only each chunk's first video stream is kept. All chunks must share codec,
    size, pixel format, frame rate and codec headers; a :class:`MediaError` names the first chunk that differs
    and how, before anything is written. ``out`` is written to a temporary file beside it and renamed, so it
    never exists half-written; its suffix picks the container (keep the chunks').
    """
    paths = [Path(c) for c in chunks]
    out = Path(out)
    if not paths:
        raise MediaError(f"{out}: no chunks to concatenate")
    if any(c.resolve() == out.resolve() for c in paths):
        raise MediaError(f"{out}: the output must not be one of the chunks")
    infos = [_inspect_chunk(p) for p in paths]
    reference = infos[0].signature
    for info in infos[1:]:
        if info.signature != reference:
            raise MediaError(
                f"{info.path}: cannot be joined to {paths[0]} without re-encoding: "
                f"{_describe_mismatch(reference, info.signature)}; render every chunk with the same writer "
                "arguments"
            )
    max_delay_s = max(info.reorder_delay_s for info in infos)
    tmp = out.with_name(f".{out.stem}.partial{out.suffix}")
    n_frames = 0
    last_dts_s: Fraction | None = None
    try:
        with av.open(str(tmp), mode="w", container_options=_BITEXACT) as dst:
            out_stream: Any = None
            for info in infos:
                with _open_chunk(info.path) as src:
                    stream = src.streams.video[0]
                    if out_stream is None:
                        out_stream = dst.add_stream_from_template(stream, opaque=True)  # copy, no encoder
                    tb = stream.time_base
                    # Offsets in this chunk's own ticks (chunks may differ in time base; the muxer rescales).
                    pts_offset = round(Fraction(n_frames) / reference.fps / tb) - (stream.start_time or 0)
                    dts_offset = pts_offset - round((max_delay_s - info.reorder_delay_s) / tb)
                    for packet in src.demux(stream):
                        if not packet.size:  # the demuxer's end-of-stream marker
                            continue
                        if packet.pts is None or packet.dts is None:
                            raise MediaError(f"{info.path}: packet without timestamps; cannot shift it")
                        packet.pts += pts_offset
                        packet.dts += dts_offset
                        dts_s = Fraction(packet.dts) * tb
                        if last_dts_s is not None and dts_s <= last_dts_s:
                            raise MediaError(
                                f"{info.path}: decode timestamp {float(dts_s):.4f} s is not after the "
                                f"previous packet's ({float(last_dts_s):.4f} s); the chunk's timestamps are "
                                "not a constant-rate stream from a writer here"
                            )
                        last_dts_s = dts_s
                        packet.stream = out_stream
                        dst.mux(packet)
                        n_frames += 1
        tmp.replace(out)
    except (av.FFmpegError, OSError) as exc:
        tmp.unlink(missing_ok=True)
        raise MediaError(f"{out}: concatenation failed ({exc})") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return probe_video(out)


# ---- previews ------------------------------------------------------------------------------------------

_FONT = cv2.FONT_HERSHEY_SIMPLEX


def fit_height(image: RGBImage, height: int, even_width: bool = False) -> RGBImage:
    """Resize an RGB image to ``height`` rows keeping its aspect ratio (area averaging, which does not alias
    when shrinking); ``even_width`` rounds the width to an even number, as yuv420p video needs."""
    width = max(1, int(round(image.shape[1] * height / image.shape[0])))
    if even_width:
        width = max(2, 2 * int(round(width / 2)))
    if image.shape[:2] == (height, width):
        return image
    return np.asarray(cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA), dtype=np.uint8)


def draw_label(image: RGBImage, text: str, scale: float = 0.45) -> RGBImage:
    """A copy of ``image`` with ``text`` at its top-left corner, white on a black outline (readable on any
    background)."""
    out = np.ascontiguousarray(image).copy()
    (_, text_h), _ = cv2.getTextSize(text, _FONT, scale, 1)
    origin = (4, 4 + text_h)
    cv2.putText(out, text, origin, _FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, origin, _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _check_rgb(image: NDArray[Any], what: str) -> RGBImage:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise MediaError(f"{what}: expected an RGB uint8 HxWx3 image, got {image.dtype} {image.shape}")
    return image


def evenly_spaced(n: int, k: int) -> list[int]:
    """``min(n, k)`` indices into ``range(n)`` spread evenly from the first to the last."""
    if n <= k:
        return list(range(n))
    if k == 1:
        return [0]
    return [int(round(i * (n - 1) / (k - 1))) for i in range(k)]


def contact_sheet(
    frames: Mapping[str, Sequence[RGBImage]],
    n_columns: int = 8,
    tile_height: int = 160,
    gap: int = 2,
    label_frames: bool = True,
) -> RGBImage:
    """One row per key of ``frames`` (cameras of a trajectory, or trajectories of a camera), each showing
    ``n_columns`` frames evenly spaced from its first to its last, as an RGB uint8 image.

    Every tile is resized (area averaging) to ``tile_height`` rows keeping its aspect ratio; a label column
    on the left names the row, and ``label_frames`` writes each tile's frame index (``#i``) in its corner.
    Rows with fewer frames than ``n_columns`` show all of them; narrower rows are padded black.
    """
    if not frames:
        raise MediaError("contact_sheet: no rows (frames is empty)")
    if n_columns < 1 or tile_height < 8:
        raise MediaError(
            f"contact_sheet: need n_columns >= 1 and tile_height >= 8, got {n_columns}, {tile_height}"
        )
    scale = 0.5
    label_w = 12 + max(cv2.getTextSize(name, _FONT, scale, 1)[0][0] for name in frames)
    rows = []
    for name, row_frames in frames.items():
        if len(row_frames) == 0:
            raise MediaError(f"contact_sheet: row {name!r} has no frames")
        tiles = []
        for i in evenly_spaced(len(row_frames), n_columns):
            tile = fit_height(_check_rgb(np.asarray(row_frames[i]), f"row {name!r} frame {i}"), tile_height)
            tiles.append(draw_label(tile, f"#{i}", 0.4) if label_frames else tile)
            tiles.append(np.zeros((tile_height, gap, 3), dtype=np.uint8))
        label = np.zeros((tile_height, label_w, 3), dtype=np.uint8)
        (_, text_h), _ = cv2.getTextSize(name, _FONT, scale, 1)
        cv2.putText(
            label, name, (6, (tile_height + text_h) // 2), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA
        )
        rows.append(np.hstack([label, *tiles[:-1]]))
    width = max(r.shape[1] for r in rows)
    padded = []
    for r in rows:
        padded.append(np.pad(r, ((0, gap), (0, width - r.shape[1]), (0, 0))))
    return np.ascontiguousarray(np.vstack(padded)[:-gap] if gap else np.vstack(padded))


def tile_side_by_side(images: Mapping[str, RGBImage], height: int) -> RGBImage:
    """Images resized (area averaging) to ``height`` rows, even widths, labelled with their keys, in a row."""
    return np.hstack(
        [
            draw_label(fit_height(_check_rgb(np.asarray(img), name), height, even_width=True), name)
            for name, img in images.items()
        ]
    )


def preview_video(
    cameras: Mapping[str, Iterable[RGBImage] | Path],
    out: Path,
    fps: float,
    height: int = 240,
    stride: int = 1,
    max_frames: int | None = None,
    codec: CodecName = "h264",
) -> Path:
    """A short MP4 of one trajectory with its cameras side by side, each resized to ``height`` rows and
    labelled with its name.

    ``cameras`` maps camera name -> frames (RGB uint8 arrays, e.g. :func:`services.demo.media.iter_video`)
    or a video path; all must have the same frame count. Every ``stride``-th frame is kept, played at
    ``fps / stride`` so the preview runs in real time, up to ``max_frames`` frames. Returns ``out``.
    """
    if not cameras:
        raise MediaError(f"{out}: preview_video needs at least one camera")
    if height < 2 or height % 2:
        raise MediaError(f"{out}: preview height must be even and >= 2, got {height}")
    if stride < 1 or (max_frames is not None and max_frames < 1):
        raise MediaError(f"{out}: stride and max_frames must be >= 1, got {stride}, {max_frames}")
    names = list(cameras)
    streams = [iter(iter_video(s) if isinstance(s, Path) else s) for s in cameras.values()]
    writer: CameraVideoWriter | None = None
    index = 0
    try:
        while max_frames is None or writer is None or writer.n_frames < max_frames:
            step = [next(s, None) for s in streams]
            frame = [f for f in step if f is not None]
            if not frame:
                break
            if len(frame) < len(step):
                ended = [n for n, f in zip(names, step, strict=True) if f is None]
                raise MediaError(f"{out}: cameras {ended} end at frame {index}, before the others")
            if index % stride == 0:
                tiled = tile_side_by_side(dict(zip(names, frame, strict=True)), height)
                if writer is None:
                    writer = CameraVideoWriter(out, tiled.shape[1], tiled.shape[0], fps / stride, codec=codec)
                writer.add(tiled)
            index += 1
        if writer is None:
            raise MediaError(f"{out}: the cameras have no frames")
        writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return out

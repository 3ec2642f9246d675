"""Contact sheet of a demo bundle: what a person looks at first.

One row per sampled frame (``per_segment`` evenly spaced frames inside each segment): the
head RGB with the object masks tinted, the head depth (turbo colour map,
0-5 m, black = no reading) and every other camera's RGB.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from services.demo.reader import Bundle, open_bundle

MASK_TINTS = [(0, 200, 0), (0, 120, 255), (255, 0, 200), (255, 200, 0)]
ROW_HEIGHT = 200


def sample_frames(bundle: Bundle, per_segment: int = 2) -> list[int]:
    """Frames at evenly spaced fractions of each segment (or of the whole demo without segments)."""
    m = bundle.manifest
    spans = [(s.start, s.end) for s in m.segments] or [(0, m.n_frames)]
    out = []
    for a, b in spans:
        out += [int(a + (b - a) * (k + 0.5) / per_segment) for k in range(per_segment)]
    return sorted(set(min(f, m.n_frames - 1) for f in out))


def _fit(img: NDArray[np.uint8], height: int) -> NDArray[np.uint8]:
    w = max(1, int(round(img.shape[1] * height / img.shape[0])))
    return np.asarray(cv2.resize(img, (w, height), interpolation=cv2.INTER_AREA), dtype=np.uint8)


def _label(img: NDArray[np.uint8], text: str) -> NDArray[np.uint8]:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def frame_row(bundle: Bundle, frame: int, height: int = ROW_HEIGHT) -> NDArray[np.uint8]:
    m = bundle.manifest
    head = m.head_camera
    rgb = bundle.rgb(head, frame).copy()
    for k, obj in enumerate(m.object_names()):
        mask = bundle.mask(head, obj, frame)
        if mask is not None and mask.any():
            tint = np.asarray(MASK_TINTS[k % len(MASK_TINTS)], dtype=np.float32)
            rgb[mask] = (0.5 * rgb[mask] + 0.5 * tint).astype(np.uint8)
    seg = next((s for s in m.segments if s.start <= frame < s.end), None)
    what = f"{seg.kind} {seg.label or seg.object or ''}".strip() if seg else ""
    tiles = [_label(_fit(rgb, height), f"{head} #{frame} {what}")]
    if bundle.has_depth(head):
        d = bundle.depth_mm(head, frame).astype(np.float32)
        col = cv2.applyColorMap((np.clip(d / 5000.0, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[
            ..., ::-1
        ]
        col[d == 0] = 0
        tiles.append(_label(_fit(np.ascontiguousarray(col), height), "depth 0-5 m"))
    for cam in m.cameras:
        if cam != head:
            tiles.append(_label(_fit(bundle.rgb(cam, frame), height), cam))
    return np.hstack(tiles)


def _legend(bundle: Bundle, width: int) -> NDArray[np.uint8]:
    """A header strip: the task, and which tint marks which object's mask."""
    m = bundle.manifest
    strip = np.full((28, width, 3), 255, dtype=np.uint8)
    cv2.putText(
        strip, m.task_instruction[:80], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    x = min(width - 10, 12 + 8 * min(len(m.task_instruction), 80))
    for k, obj in enumerate(m.object_names()):
        if x + 120 > width:
            break
        cv2.rectangle(strip, (x, 8), (x + 14, 22), MASK_TINTS[k % len(MASK_TINTS)], -1)
        cv2.putText(strip, obj, (x + 18, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 9 * len(obj)
    return strip


def contact_sheet(bundle_dir: Path, out_png: Path, per_segment: int = 2) -> Path:
    """Write the contact sheet of the bundle at ``bundle_dir`` to ``out_png``."""
    bundle = open_bundle(Path(bundle_dir))
    rows = [frame_row(bundle, f) for f in sample_frames(bundle, per_segment)]
    rows.insert(0, _legend(bundle, max(r.shape[1] for r in rows)))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0))) for r in rows]
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_png), np.vstack(rows)[..., ::-1]):
        raise OSError(f"could not write {out_png} (use a .png path in a writable folder)")
    return out_png

"""Procedural, seeded, tileable textures (numpy) for the simulated houses, cached as PNG files.

Every texture is periodic (its left/right and top/bottom edges match) because metric-UV surfaces
repeat it every ``TextureSpec.tile_m`` metres. Textures are busy on purpose: downstream reconstruction
(ICP on depth + photometric alignment) needs high-frequency detail and edges everywhere.

Image convention: ``image[row, col]`` with row 0 at the top; texture coordinates follow OBJ/OpenGL,
so ``(u, v) = (0, 0)`` is the bottom-left corner: ``col = u * width``, ``row = (1 - v) * height``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from services.demo.sim.layout import Material, WorldLayout

CARDBOARD_ATLAS = (3, 2)  # columns x rows of the per-face cells of the cardboard texture


@dataclass(frozen=True)
class TextureSpec:
    """Pixel size of a texture and how it maps onto surfaces.

    ``tile_m`` is the side, in metres, that one copy of the texture covers on a metric-UV surface;
    None means the texture is fitted to an object (wrapped once around a can, one atlas cell per box face).
    """

    size: int
    tile_m: float | None


# ~1.95 mm per texel on every metric surface.
TEXTURE_SPECS: dict[str, TextureSpec] = {
    "wood_floor": TextureSpec(1024, 2.0),
    "tile_floor": TextureSpec(1024, 2.0),
    "plaster": TextureSpec(1024, 2.0),
    "wallpaper": TextureSpec(1024, 2.0),
    "table_wood": TextureSpec(512, 1.0),
    "shelf": TextureSpec(512, 1.0),
    "metal_bin": TextureSpec(512, 1.0),
    "cardboard": TextureSpec(512, None),
    "cola_label": TextureSpec(512, None),
}


class TextureError(KeyError):
    """An unknown texture name."""


def texture_spec(name: str) -> TextureSpec:
    try:
        return TEXTURE_SPECS[name]
    except KeyError:
        raise TextureError(f"unknown texture {name!r}; known: {sorted(TEXTURE_SPECS)}") from None


# ---------------------------------------------------------------------------------------------------
# Building blocks (all periodic on an n x n grid).


def _rng(material: Material, salt: str = "") -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(f"{material.texture}/{salt}".encode()), material.variant])


def periodic_noise(
    rng: np.random.Generator, n: int, beta: float = 2.0, aniso: tuple[float, float] = (1.0, 1.0)
) -> np.ndarray:
    """Tileable noise with power spectrum ~ 1/f^beta (zero mean, unit std), shape (n, n).

    ``aniso`` stretches frequencies along (rows, cols): (1, 8) gives streaks along the columns' axis.
    """
    fy = (np.fft.fftfreq(n)[:, None] * (n * aniso[0])).astype(np.float32)
    fx = (np.fft.rfftfreq(n)[None, :] * (n * aniso[1])).astype(np.float32)
    f2 = fx**2 + fy**2
    f2[0, 0] = 1.0
    amp = f2 ** np.float32(-beta / 4.0)
    amp[0, 0] = 0.0
    shape = amp.shape
    re, im = rng.standard_normal(shape, dtype=np.float32), rng.standard_normal(shape, dtype=np.float32)
    spec = (re + 1j * im) * amp
    out = np.fft.irfft2(spec, s=(n, n)).astype(np.float64)
    return (out - out.mean()) / (out.std() + 1e-12)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blend colour arrays ``a`` and ``b`` (..., 3) by weight ``t`` (...)."""
    t = np.clip(t, 0.0, 1.0)[..., None]
    return a * (1.0 - t) + b * t


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) pixel-centre coordinates in [0, 1)."""
    c = (np.arange(n) + 0.5) / n
    return c[:, None] * np.ones((1, n)), np.ones((n, 1)) * c[None, :]


def _wrap_dist(a: np.ndarray, b: float) -> np.ndarray:
    """Distance on the unit circle (periodic coordinate)."""
    d = np.abs(a - b) % 1.0
    return np.minimum(d, 1.0 - d)


def _stamp_rects(img: np.ndarray, rects: np.ndarray, colour: np.ndarray) -> None:
    """Paint axis-aligned rectangles ``rects`` (K, 4) = (row0, col0, row1, col1) in pixels, wrapping."""
    n_r, n_c = img.shape[:2]
    for r0, c0, r1, c1 in rects.astype(int):
        rows = np.arange(r0, r1) % n_r
        cols = np.arange(c0, c1) % n_c
        img[np.ix_(rows, cols)] = colour


def _palette(material: Material, colours: list[tuple[float, float, float]]) -> np.ndarray:
    return np.asarray(colours[material.variant % len(colours)], dtype=float)


# ---------------------------------------------------------------------------------------------------
# Generators: each returns float RGB in [0, 1], shape (n, n, 3).


def _wood_grain(rng: np.random.Generator, n: int, base: np.ndarray, rings: int, streak: float) -> np.ndarray:
    """Wood grain running along the columns: ring stripes across rows distorted by streaky noise."""
    rows, _ = _grid(n)
    warp = periodic_noise(rng, n, 2.5, (1.0, streak))
    fine = periodic_noise(rng, n, 1.0, (1.0, 6.0))
    pores = periodic_noise(rng, n, 0.2, (1.0, 4.0))
    phase = 2 * np.pi * (rings * rows + 0.35 * warp)
    grain = 0.5 + 0.5 * np.sin(phase)
    dark = base * 0.5
    img = _mix(base, dark, 0.65 * grain**3 + 0.22 * fine)
    return img * (1.0 + 0.10 * np.tanh(pores))[..., None]


def wood_floor(m: Material, n: int) -> np.ndarray:
    """Staggered planks (8 per tile, 0.25 m wide on a 2 m tile) with grain, knots and dark seams."""
    rng = _rng(m)
    base_colours = [(0.62, 0.42, 0.24), (0.72, 0.55, 0.36), (0.48, 0.30, 0.17), (0.80, 0.66, 0.48)]
    base = _palette(m, base_colours)
    img = _wood_grain(rng, n, base, rings=96, streak=10.0)
    rows_px, cols_px = np.mgrid[0:n, 0:n]
    n_planks = 8
    plank_w = n // n_planks
    plank = rows_px // plank_w
    length = n // 2
    offsets = rng.integers(0, length, n_planks)
    along = (cols_px + offsets[plank]) % length
    plank_id = plank * 4 + (cols_px + offsets[plank]) // length
    tint = 0.85 + 0.3 * rng.random(n_planks * 8)
    img *= tint[plank_id][..., None]
    seam = ((rows_px % plank_w) < 2) | (along < 2)
    img[seam] *= 0.3
    # knots: dark rings at random spots, painted on a wrapped window around each
    win = np.arange(-32, 32)
    dr, dc = np.meshgrid(win, win / 2.5, indexing="ij")
    d = np.sqrt(dr**2 + dc**2)
    knot = 1.0 - 0.45 * np.exp(-((d / 5.0) ** 2)) - 0.25 * np.abs(np.sin(d / 2.0)) * np.exp(-d / 14.0)
    for r0, c0 in rng.integers(0, n, (10, 2)):
        rr, cc = np.ix_((r0 + win) % n, (c0 + win) % n)
        img[rr, cc] *= knot[..., None]
    return img


def tile_floor(m: Material, n: int) -> np.ndarray:
    """4 x 4 marbled ceramic tiles per tile (0.5 m each on a 2 m tile), per-tile tint, grey grout."""
    rng = _rng(m)
    colours = [(0.86, 0.84, 0.80), (0.55, 0.58, 0.62), (0.78, 0.70, 0.58), (0.35, 0.38, 0.36)]
    base = _palette(m, colours)
    vein = np.abs(np.sin(3.0 * periodic_noise(rng, n, 2.2) + 2.0 * periodic_noise(rng, n, 1.6)))
    speck = periodic_noise(rng, n, 0.6)
    img = _mix(base, base * 0.45, (1.0 - vein) ** 6 * 0.9) * (1.0 + 0.06 * speck)[..., None]
    rows_px, cols_px = np.mgrid[0:n, 0:n]
    cell = n // 4
    tid = (rows_px // cell) * 4 + cols_px // cell
    img *= (0.85 + 0.3 * rng.random(16))[tid][..., None]
    grout = ((rows_px % cell) < 5) | ((cols_px % cell) < 5)
    img[grout] = np.array([0.42, 0.41, 0.39]) * (1.0 + 0.15 * speck[grout])[:, None]
    return img


def plaster(m: Material, n: int) -> np.ndarray:
    """Trowelled plaster: multi-scale mottling, trowel arcs, pores and a faint stencilled dot grid."""
    rng = _rng(m)
    colours = [(0.90, 0.87, 0.80), (0.80, 0.86, 0.88), (0.92, 0.82, 0.74), (0.78, 0.84, 0.74)]
    base = _palette(m, colours)
    mott = periodic_noise(rng, n, 2.6)
    fine = periodic_noise(rng, n, 0.9)
    trowel = np.abs(np.sin(6.0 * periodic_noise(rng, n, 3.0)))
    shade = 1.0 + 0.10 * mott + 0.10 * fine - 0.12 * (trowel < 0.08)
    pores = periodic_noise(rng, n, 0.2) > 2.6
    shade = shade - 0.35 * pores
    rows, cols = _grid(n)
    dots = (_wrap_dist(rows * 16, 0.5) ** 2 + _wrap_dist(cols * 16, 0.5) ** 2) < 0.012
    shade = shade - 0.18 * dots
    return base * shade[..., None]


def wallpaper(m: Material, n: int) -> np.ndarray:
    """Striped wallpaper with a repeating damask-like motif, printed outlines and paper grain."""
    rng = _rng(m)
    pairs = [
        ((0.78, 0.72, 0.58), (0.45, 0.22, 0.20)),
        ((0.70, 0.80, 0.78), (0.15, 0.30, 0.40)),
        ((0.88, 0.85, 0.76), (0.30, 0.38, 0.22)),
        ((0.85, 0.78, 0.82), (0.35, 0.20, 0.40)),
    ]
    light, dark = (np.asarray(c, dtype=float) for c in pairs[m.variant % len(pairs)])
    rows, cols = _grid(n)
    k = 8  # motif repeats per tile (0.25 m on a 2 m tile)
    x, y = 2 * np.pi * k * cols, 2 * np.pi * k * rows
    motif = np.sin(x) * np.cos(y) + 0.5 * np.cos(2 * x + np.sin(y)) * np.sin(2 * y)
    petals = np.abs(np.sin(3 * np.arctan2(np.sin(y), np.sin(x)))) * (np.sin(x) ** 2 + np.sin(y) ** 2)
    stripes = _wrap_dist(cols * k, 0.0) < 0.04
    t = (motif > 0.55).astype(float) + 0.6 * (np.abs(motif - 0.55) < 0.05) + 0.5 * (petals > 1.4)
    img = _mix(light, dark, np.clip(t, 0, 1))
    img[stripes] = dark * 0.8
    grain = periodic_noise(rng, n, 0.8)
    return img * (1.0 + 0.06 * grain + 0.05 * periodic_noise(rng, n, 2.4))[..., None]


def table_wood(m: Material, n: int) -> np.ndarray:
    """Table-top wood: 4 glued boards per metre with distinct grain and dark joints."""
    rng = _rng(m)
    base = _palette(m, [(0.55, 0.33, 0.18), (0.75, 0.58, 0.40), (0.52, 0.32, 0.19), (0.68, 0.47, 0.30)])
    img = _wood_grain(rng, n, base, rings=60, streak=14.0)
    rows_px = np.arange(n)[:, None] * np.ones((1, n), dtype=int)
    board = rows_px // (n // 4)
    img *= (0.88 + 0.24 * rng.random(4))[board][..., None]
    img[(rows_px % (n // 4)) < 2] *= 0.4
    return img


def shelf(m: Material, n: int) -> np.ndarray:
    """Laminated particle board: speckled chips under a light wood-print with printed lines."""
    rng = _rng(m)
    base = _palette(m, [(0.80, 0.72, 0.58), (0.92, 0.92, 0.90), (0.50, 0.40, 0.31), (0.55, 0.62, 0.70)])
    img = _wood_grain(rng, n, base, rings=40, streak=18.0)
    chips = periodic_noise(rng, n, 0.4)
    img *= (1.0 + 0.10 * np.tanh(chips))[..., None]
    rows, cols = _grid(n)
    lines = (_wrap_dist(rows * 10, 0.0) < 0.015) | (_wrap_dist(cols * 10, 0.0) < 0.008)
    img[lines] *= 0.7
    return img


def metal_bin(m: Material, n: int) -> np.ndarray:
    """Brushed steel with a perforation grid, seams, scratches and a painted stripe."""
    rng = _rng(m)
    base = _palette(m, [(0.62, 0.64, 0.66), (0.30, 0.42, 0.30), (0.70, 0.66, 0.58), (0.25, 0.30, 0.45)])
    brushed = periodic_noise(rng, n, 1.2, (1.0, 20.0))
    img = base * (1.0 + 0.15 * brushed)[..., None]
    rows, cols = _grid(n)
    k = 20  # 5 cm hole pitch on a 1 m tile
    holes = (_wrap_dist(rows * k, 0.5) ** 2 + _wrap_dist(cols * k, 0.5) ** 2) < 0.035
    img[holes] = 0.08
    rim = (_wrap_dist(rows * k, 0.5) ** 2 + _wrap_dist(cols * k, 0.5) ** 2 < 0.06) & ~holes
    img[rim] *= 1.35
    seam = _wrap_dist(cols * 4, 0.0) < 0.01
    img[seam] *= 0.45
    stripe = _wrap_dist(rows * 2, 0.25) < 0.04
    img[stripe] = np.array([0.85, 0.70, 0.10]) * (1.0 + 0.1 * brushed[stripe])[:, None]
    for _ in range(40):  # scratches: short bright line segments
        r0, c0 = rng.integers(0, n, 2)
        ang, length = rng.uniform(-0.4, 0.4), rng.integers(20, 90)
        t = np.arange(length)
        rr = (r0 + (t * np.sin(ang)).astype(int)) % n
        cc = (c0 + (t * np.cos(ang)).astype(int)) % n
        img[rr, cc] = np.minimum(img[rr, cc] * 1.6, 1.0)
    return np.clip(img, 0.0, 1.0)


def cardboard(m: Material, n: int) -> np.ndarray:
    """Cardboard atlas of 3 x 2 cells (one per box face): corrugation, tape, print marks unique per cell.

    Cell ``i`` (0..5, row-major from the top-left) carries ``i + 1`` square marks and its own text block,
    so every face of the box (and its in-plane rotation) can be told apart.
    """
    rng = _rng(m)
    base = _palette(m, [(0.66, 0.50, 0.32), (0.72, 0.58, 0.40), (0.58, 0.44, 0.28), (0.78, 0.70, 0.56)])
    rows, cols = _grid(n)
    corr = 0.5 + 0.5 * np.sin(2 * np.pi * 90 * cols + 0.6 * periodic_noise(rng, n, 2.0))
    fibres = periodic_noise(rng, n, 0.7)
    img = base * (1.0 + 0.06 * corr + 0.08 * fibres + 0.06 * periodic_noise(rng, n, 2.5))[..., None]
    ink = np.array([0.10, 0.08, 0.08])
    red_ink = np.array([0.65, 0.10, 0.08])
    ncol, nrow = CARDBOARD_ATLAS
    cw, ch = n // ncol, n // nrow
    for i in range(ncol * nrow):
        r0, c0 = (i // ncol) * ch, (i % ncol) * cw
        cell = img[r0 : r0 + ch, c0 : c0 + cw]
        cell[:4], cell[-4:], cell[:, :4], cell[:, -4:] = (
            0.3 * cell[:4],
            0.3 * cell[-4:],
            0.3 * cell[:, :4],
            0.3 * cell[:, -4:],
        )
        # arrow "this side up" near the top-left: triangle over a bar
        rr, cc = np.mgrid[0:ch, 0:cw]
        ax, ay = cw * 0.2, ch * 0.18
        tri = (rr > ay - 18) & (rr < ay) & (np.abs(cc - ax) < (rr - (ay - 18)) * 0.8)
        bar = (rr >= ay) & (rr < ay + 26) & (np.abs(cc - ax) < 5)
        cell[tri | bar] = ink
        # i + 1 marks along the bottom edge
        for k in range(i + 1):
            cell[ch - 30 : ch - 14, 12 + k * 24 : 28 + k * 24] = red_ink
        # text-like lines of random word lengths
        for line in range(5):
            col = int(cw * 0.38)
            row = int(ch * 0.12) + line * 16 + i * 3
            while col < cw - 20:
                word = int(rng.integers(6, 28))
                cell[row : row + 7, col : min(col + word, cw - 12)] = ink
                col += word + int(rng.integers(4, 9))
        # barcode
        bc_col, bc_row = int(cw * 0.55), int(ch * 0.62)
        widths = rng.integers(1, 5, 24)
        x = bc_col
        for j, wd in enumerate(widths):
            if j % 2 == 0:
                cell[bc_row : bc_row + 36, x : x + wd] = ink
            x += int(wd)
        # tape strip across the cell middle (lighter, glossy)
        cell[ch // 2 - 10 : ch // 2 + 10] = np.clip(cell[ch // 2 - 10 : ch // 2 + 10] * 1.25 + 0.05, 0, 1)
    return np.clip(img, 0.0, 1.0)


def cola_label(m: Material, n: int) -> np.ndarray:
    """Cola can wrap (u around the can, v up): silver rims at top/bottom, red body, white wave ribbon,
    white lettering blocks and small black text; the wave has an integer number of periods so u wraps."""
    rng = _rng(m)
    red = _palette(m, [(0.78, 0.04, 0.06), (0.70, 0.02, 0.10), (0.82, 0.08, 0.04)])
    rows, cols = _grid(n)
    v = 1.0 - rows
    img = red * (1.0 + 0.08 * periodic_noise(rng, n, 2.0) + 0.04 * periodic_noise(rng, n, 0.8))[..., None]
    wave = 0.45 + 0.10 * np.sin(2 * np.pi * 2 * cols) + 0.03 * np.sin(2 * np.pi * 7 * cols)
    ribbon = np.abs(v - wave) < 0.035
    img[ribbon] = 0.95
    img[np.abs(v - wave - 0.06) < 0.008] = 0.95
    # "logo" strokes: white blobs of random ellipses in the upper band, twice around the can
    rr, cc = np.mgrid[0:n, 0:n]
    for k in range(2):
        for _ in range(9):
            cu = (k * 0.5 + rng.uniform(0.05, 0.40)) * n
            cv = (1.0 - rng.uniform(0.62, 0.78)) * n
            a, b = rng.uniform(6, 26), rng.uniform(3, 9)
            th = rng.uniform(0, np.pi)
            dx, dy = cc - cu, rr - cv
            x = dx * np.cos(th) + dy * np.sin(th)
            y = -dx * np.sin(th) + dy * np.cos(th)
            img[(x / a) ** 2 + (y / b) ** 2 < 1.0] = 0.97
    # small black "nutrition text" lines low on the can
    for line in range(6):
        row = int((1.0 - 0.22 + line * 0.022) * n) % n
        col = int(0.6 * n)
        while col < int(0.92 * n):
            word = int(rng.integers(3, 14))
            img[row : row + 3, col : col + word] = 0.05
            col += word + 3
    # silver rims
    rim = (v > 0.92) | (v < 0.06)
    brushed = periodic_noise(rng, n, 1.0, (12.0, 1.0))
    img[rim] = np.array([0.75, 0.76, 0.78]) * (1.0 + 0.12 * brushed[rim])[:, None]
    img[(np.abs(v - 0.92) < 0.004) | (np.abs(v - 0.06) < 0.004)] = 0.25
    return np.clip(img, 0.0, 1.0)


_GENERATOR_HASH = hashlib.sha1(Path(__file__).read_bytes()).hexdigest()[:12]

GENERATORS: dict[str, Callable[[Material, int], np.ndarray]] = {
    "wood_floor": wood_floor,
    "tile_floor": tile_floor,
    "plaster": plaster,
    "wallpaper": wallpaper,
    "table_wood": table_wood,
    "shelf": shelf,
    "metal_bin": metal_bin,
    "cardboard": cardboard,
    "cola_label": cola_label,
}


def make_texture(material: Material) -> np.ndarray:
    """The texture image of ``material`` as uint8 RGB (H, W, 3), row 0 at the top (deterministic)."""
    spec = texture_spec(material.texture)
    img = GENERATORS[material.texture](material, spec.size)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def texture_path(root: Path, material: Material) -> Path:
    return root / f"{material.key}.png"


def write_texture(root: Path, material: Material) -> Path:
    """Write ``material``'s PNG under ``root`` unless it is already there; returns its path.

    Images are generated once into ``default_texture_root()`` and copied from there. Writes are
    atomic (temp file + rename) so that concurrent writers never expose a partial file.
    """
    path = texture_path(Path(root), material)
    if path.exists():
        return path
    cached = texture_path(default_texture_root(), material)
    if not cached.exists():
        _atomic_write(cached, lambda tmp: Image.fromarray(make_texture(material)).save(tmp, format="PNG"))
    if path != cached:
        _atomic_write(path, lambda tmp: shutil.copyfile(cached, tmp))
    return path


def _atomic_write(path: Path, write: Callable[[str], object]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def default_texture_root() -> Path:
    """The shared texture cache folder, ``$TMPDIR/wanda-textures/<hash of this module>``: a changed
    generator never reads stale PNGs."""
    return Path(tempfile.gettempdir()) / "wanda-textures" / _GENERATOR_HASH


def texture_dir(layout: WorldLayout, root: Path | None = None) -> Path:
    """A folder holding the PNG of every material of ``layout`` (``<material.key>.png``).

    ``root`` defaults to ``default_texture_root()``; textures depend only on the material, so the
    folder is shared between layouts and each PNG is written once.
    """
    folder = Path(root) if root is not None else default_texture_root()
    for material in layout.materials():
        write_texture(folder, material)
    return folder


def load_texture(root: Path, material: Material) -> np.ndarray:
    """uint8 RGB (H, W, 3) of ``material`` from the cache folder (written first if missing)."""
    with Image.open(write_texture(root, material)) as im:
        return np.asarray(im.convert("RGB"))


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinearly sample uint8 RGB ``image`` at texture coordinates ``uv`` (N, 2) (OpenGL convention,
    v up, clamped to the image); returns float RGB in [0, 1], shape (N, 3)."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0.0, w - 1.0)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    img = image.astype(np.float64) / 255.0
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bottom * fy

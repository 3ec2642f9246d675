"""The lane-vectorised row compositor (``splat_rows_numba``) against the scalar compiled one."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.rendering import splat_composite_numba as scalar
from services.rendering import splat_raster as sr
from services.rendering.splat_prep_numba import prepare_splats
from services.rendering.splat_rows_numba import LANES, composite_rows
from services.rendering.splats import SplatCamera

ROOT = Path(__file__).resolve().parents[1]


def test_generated_module_is_up_to_date() -> None:
    cmd = [sys.executable, "scripts/gen_splat_rows.py", "--check"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True)
    assert r.returncode == 0, r.stderr.decode()


def _dense_view(n: int, width: int, height: int, seed: int) -> tuple[np.ndarray, ...]:
    """A camera at the origin looking down +z at ``n`` opaque, partly overlapping discs in two layers
    (near one at 1-2 m, far one at 4-5 m), so pixels end early, run to the far layer, or see gaps."""
    rng = np.random.default_rng(seed)
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    cam = SplatCamera(K=K, T_world_cam=np.eye(4), width=width, height=height, near=0.1, far=50.0)
    z = np.where(rng.random(n) < 0.6, rng.uniform(1.0, 2.0, n), rng.uniform(4.0, 5.0, n))
    xy = rng.uniform(-0.75, 0.75, (n, 2)) * z[:, None] * np.array([width, height]) / (2 * f)
    means = np.column_stack([xy, z]).astype(np.float32)
    sigma = rng.uniform(0.004, 0.05, (n, 1)) * z[:, None]
    log_scales = np.log(np.column_stack([sigma, sigma * rng.uniform(0.3, 1.0, (n, 1)), sigma * 0.05]))
    quats = rng.normal(size=(n, 4))
    sh = np.zeros((n, 1, 3))
    sh[:, 0] = (rng.random((n, 3)) - 0.5) / 0.28209479177387814
    logits = rng.normal(2.5, 1.5, n)
    table, starts, counts, pairs, _ = prepare_splats(
        means,
        quats.astype(np.float32),
        log_scales.astype(np.float32),
        sh.astype(np.float32),
        logits.astype(np.float32),
        0,
        cam.T_cam_world,
        K,
        width,
        height,
        cam.near,
        cam.far,
        sr.guard_band_limits(cam),
        LANES,
        sr.DILATION,
        sr.SIGMA_EXTENT,
        sr.ALPHA_MIN,
    )
    return table, starts, counts, pairs


@pytest.mark.parametrize(("width", "height", "seed"), [(101, 77, 0), (64, 48, 1), (224, 224, 2)])
def test_row_compositor_matches_the_scalar_one(width: int, height: int, seed: int) -> None:
    table, starts, counts, pairs = _dense_view(3000, width, height, seed)
    n_tx = (width + LANES - 1) // LANES
    args = (starts, counts, pairs, n_tx)
    limits = (sr.ALPHA_MIN, math.log(sr.ALPHA_MAX), sr.T_MIN)
    ref = scalar._composite_tiles(table.astype(np.float64), *args, LANES, width, height, *limits)
    rows = composite_rows(table.astype(np.float32), *args, width, height, *limits)
    assert rows.dtype == np.float32 and rows.shape == (height, width, 5)
    alpha = ref[..., 4]
    assert 0.05 < float((alpha > 0.999).mean()) < 0.95  # some pixels saturate, some do not
    # colour and coverage: float32 sums and the polynomial exp; depth sums scale with z (<= 5 m)
    err = np.abs(rows - ref)
    assert float(err[..., [0, 1, 2, 4]].max()) < 1 / 255
    assert float(err[..., [0, 1, 2, 4]].mean()) < 1e-4
    assert float(err[..., 3].max()) < 5 / 255
    # composite_tiles dispatches float32 tables with LANES-px tiles to the row kernel
    via = scalar.composite_tiles(table.astype(np.float32), *args, LANES, width, height, *limits)
    np.testing.assert_array_equal(via, rows)


def test_row_kernel_is_vectorised() -> None:
    """SLP vectorisation is what makes the kernel fast (module docstring): its machine code uses
    8-float vector registers."""
    from services.rendering import splat_rows_numba

    dispatcher = splat_rows_numba._compile(cache=False)  # as _kernel() compiles it, without the disk cache
    asm = "\n".join(dispatcher.inspect_asm().values())
    assert asm.count("ymm") + asm.count("zmm") > 50

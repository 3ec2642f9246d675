"""Totals over a job's render shards (their ``*_render.json`` records)."""

from __future__ import annotations

from typing import Any


def render_summary(renders: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals of the render shards' ``*_render.json``: trajectories, steps, data seconds, wall-clock ms per
    step (all cameras) by part, devices, and per world and camera the hole fraction (pixels that neither
    splats nor foreground covered, from the renders alone: it needs no ground truth) weighted by steps."""
    steps = sum(r["steps"][1] - r["steps"][0] for r in renders)
    parts: dict[str, float] = {}
    for r in renders:
        n = r["steps"][1] - r["steps"][0]
        for k, v in r["ms_per_step"].items():
            parts[k] = parts.get(k, 0.0) + v * n
    holes: dict[str, dict[str, list[float]]] = {}
    for r in renders:
        n = r["steps"][1] - r["steps"][0]
        for cam, v in r.get("hole_fraction", {}).items():
            acc = holes.setdefault(r["world"], {}).setdefault(cam, [0.0, 0.0])
            acc[0] += v * n
            acc[1] += n
    return {
        "trajectories": len({(r["world"], r["robot"], r["trajectory"]) for r in renders}),
        "shards": len(renders),
        "steps": steps,
        "cameras": max(len(r["cameras"]) for r in renders),
        "data_s": round(sum(r["data_s"] for r in renders), 3),
        "ms_per_step": round(1e3 * sum(r["wall_s"] for r in renders) / max(steps, 1), 1),
        "ms_per_step_by_part": {k: round(v / max(steps, 1), 1) for k, v in parts.items()},
        "devices": sorted({r["device"] for r in renders}),
        "resolution": sorted({r["resolution"] for r in renders}),
        "hole_fraction": {
            w: {c: round(a / max(n, 1), 5) for c, (a, n) in cams.items()} for w, cams in holes.items()
        },
    }

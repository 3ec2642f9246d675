"""``report.html``: the report as one self-contained page (figures and the preview video inlined as data
URIs, no external assets), readable offline and served as a job artifact like any other file. Every
string from the report is HTML-escaped."""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from html import escape
from typing import Any

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2rem auto;max-width:1100px;
color:#1d2330;padding:0 1rem}
h1{font-size:1.5rem}.failed{background:#fdecea;border:1px solid #e5a29b;color:#8a1c12;padding:.7rem 1rem;
border-radius:6px}h2{font-size:1.15rem;margin-top:2rem;border-bottom:1px solid #dde;padding-bottom:.3rem}
table{border-collapse:collapse;margin:.5rem 0}td,th{border:1px solid #d8dbe4;padding:.3rem .6rem;
text-align:right}th{background:#f1f3f8}td:first-child,th:first-child{text-align:left}
.cards{display:flex;gap:1rem;flex-wrap:wrap}.card{background:#f5f7fb;border:1px solid #dde;
border-radius:8px;padding:.6rem 1rem;min-width:9rem}.card b{display:block;font-size:1.3rem}
figure{margin:1rem 0}figure img,video{max-width:100%;border:1px solid #dde}figcaption{color:#556;
font-size:.9rem}.muted{color:#667}pre{background:#f5f7fb;padding:.6rem;overflow:auto}
"""


@dataclass(frozen=True)
class Media:
    title: str
    data: bytes
    mime: str  # image/png or video/mp4


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e-3 and v != 0 else f"{v:,.{digits}f}".rstrip("0").rstrip(".")
    return escape(str(v))


def _table(headers: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cost_section(cost: dict[str, Any]) -> str:
    p = cost["paper"]
    ru = escape(cost["render_unit"])
    rows = [
        ["Data (h)", cost["data_h"], p["data_h"]],
        [f"Plan ({escape(cost['plan_unit'])}; paper: wall-h on 192 cores)", cost["plan_h"], p["plan_h"]],
        [f"FG render ({ru}; paper: L40S GPU-h)", cost["fg_h"], p["fg_h"]],
        [f"BG render ({ru}; paper: L40S GPU-h)", cost["bg_h"], p["bg_h"]],
        [f"Other render: composite, encode, setup ({ru})", cost["other_render_h"], None],
        [f"Render ({ru}; paper: L40S GPU-h)", cost["render_h"], p["render_h"]],
        ["Render h per data-h", cost["render_h_per_data_h"], p["render_h_per_data_h"]],
        ["All stages: core-h + GPU-h", cost["total_h"], None],
        ["All stages h per data-h", cost["h_per_data_h"], p["h_per_data_h"]["wanda_1gpu"]],
    ]
    stages = [
        [name, r["shards"], r["core_h"], r["gpu_h"], r["wall_h"], ", ".join(r["devices"])]
        for name, r in cost["by_stage"].items()
    ]
    devices = ", ".join(cost["render_devices"]) or "—"
    return (
        "<h2>Cost</h2><p class=muted>Measured from this job's shard rows (render on "
        f"{escape(devices)}); the paper's figures beside ours are its totals for 251.6 data-hours.</p>"
        + _table(["", "this job", "paper"], rows)
        + _table(["stage", "shards", "core-h", "GPU-h", "wall-h (sum of shards)", "devices"], stages)
    )


def _yield_section(report: dict[str, Any]) -> str:
    y = report["yield"]
    plan = y.get("plan") or {}
    rows = [
        ["configurations sampled", y["configure"]["configurations"]],
        ["trajectories requested", plan.get("requested")],
        ["trajectories accepted (checked)", plan.get("accepted")],
        ["planning yield", f"{100 * plan['yield']:.0f}%" if plan.get("yield") is not None else None],
        ["trajectories rendered", y["render"]["trajectories"]],
        ["episodes packaged", y["package"]["episodes"]],
    ]
    out = "<h2>Yield</h2>" + _table(["", ""], rows)
    causes = plan.get("failed_attempts_by_cause") or {}
    if causes:
        out += "<p>Failed planning attempts by cause:</p>" + _table(
            ["cause", "attempts"], [[k, v] for k, v in sorted(causes.items(), key=lambda kv: -kv[1])]
        )
    groups = plan.get("by_world_robot") or {}
    if groups:
        out += _table(
            ["world robot", "requested", "accepted", "yield", "data s", "plan CPU s"],
            [
                [k, g["requested"], g["accepted"], g["yield"], g["data_s"], g["cpu_s"]]
                for k, g in groups.items()
            ],
        )
    health = [
        [
            name,
            h["shards"],
            h["retried"],
            h.get("re_executed", 0),
            "; ".join(f"#{e['shard']}: {e['error']}" for e in h["errors"]) or "—",
        ]
        for name, h in report["stages"].items()
    ]
    return (
        out + "<p>Shards per stage (retried = needed more than one attempt; re-executed = ran more than once,"
        " e.g. after its worker was lost):</p>"
        + _table(["stage", "shards", "retried", "re-executed", "errors met"], health)
    )


def _cse_section(cse: dict[str, Any]) -> str:
    out = f"<h2>Corrective State Expansion</h2><p>CSE {'on' if cse['enabled'] else 'off'}.</p>"
    out += _table(
        ["expansion type", "accepted trajectories"], [[k, v] for k, v in cse["expansion_types"].items()]
    )
    if cse["applied"]:
        out += _table(["expansion applied", "times"], [[k, v] for k, v in cse["applied"].items()])
    cov = cse["coverage"]
    if cov:
        out += _table(
            [
                "label",
                "trajectories",
                "object std in base frame x / y (m)",
                "object area (m², 2 cm cells)",
                "start area (m², 10 cm cells)",
            ],
            [
                [
                    k,
                    c["trajectories_with_contacts"],
                    " / ".join(f"{v:.3f}" for v in c["object_base_std_m"]),
                    c["object_base_area_m2"],
                    c["start_area_m2"],
                ]
                for k, c in cov.items()
            ],
        )
    drift = cse.get("drift_coverage") or {}
    if drift:
        metrics = sorted({m for g in drift.values() for m in g})
        out += (
            "<p>Drift coverage: of the states a policy drifting off this job's nominal paths reaches "
            "(its trajectories with their expansions removed), the share that some state of the data lies "
            "within tolerance of (docs/cse.md).</p>"
            + _table(
                ["world robot", *metrics],
                [
                    [g, *(f"{v[m]:.3f}" if v.get(m) is not None else None for m in metrics)]
                    for g, v in drift.items()
                ],
            )
        )
    return out


def _completeness_section(render: dict[str, Any] | None) -> str:
    """Per world and camera, the fraction of rendered pixels neither splats nor the foreground covered
    (from the renders alone, so real demos get it too); the novel-view sheets are under Figures."""
    holes = (render or {}).get("hole_fraction") or {}
    if not holes:
        return ""
    cameras = sorted({c for cams in holes.values() for c in cams})
    rows = [[w, *(f"{cams[c]:.4f}" if c in cams else None for c in cameras)] for w, cams in holes.items()]
    return (
        "<h2>World completeness</h2><p class=muted>Hole fraction of the rendered trajectories: pixels that "
        "neither the world's splats nor the robot and objects cover (0 is a filled world).</p>"
        + _table(["world", *cameras], rows)
    )


def _robots_section(by_robot: dict[str, dict[str, Any]]) -> str:
    if not by_robot:
        return ""
    rows = [
        [
            robot,
            f"{r['accepted']} / {r['requested']}",
            _fmt(r["yield"]),
            r["plan_cpu_s"],
            r["render_s"],
            r["episodes"],
            r["data_s"],
            _fmt(r["s_per_data_s"]),
        ]
        for robot, r in by_robot.items()
    ]
    return "<h2>Per robot</h2>" + _table(
        ["robot", "accepted", "yield", "plan CPU-s", "render s", "episodes", "data s", "s per data s"], rows
    )


def _datasets_section(datasets: list[dict[str, Any]]) -> str:
    rows = [
        [
            d["robot"],
            d["episodes"],
            d["frames"],
            d["data_s"],
            ", ".join(d["cameras"]),
            ", ".join(
                f"{k} ({v['files']} files, {v['bytes'] / 1e6:.1f} MB)" for k, v in d["formats"].items()
            ),
        ]
        for d in datasets
    ]
    return "<h2>Datasets</h2>" + _table(
        ["robot", "episodes", "frames", "seconds", "cameras", "formats"], rows
    )


def _media(items: list[Media]) -> str:
    out = []
    for m in items:
        uri = f"data:{m.mime};base64,{base64.b64encode(m.data).decode()}"
        tag = (
            f'<video controls muted loop src="{uri}"></video>'
            if m.mime.startswith("video/")
            else f'<img alt="{escape(m.title)}" src="{uri}">'
        )
        out.append(f"<figure>{tag}<figcaption>{escape(m.title)}</figcaption></figure>")
    return "".join(out)


def _verdict_banner(verdict: dict[str, Any]) -> str:
    """The reason the job failed, first thing on the page (the causes table is under Yield)."""
    if not verdict.get("failed"):
        return ""
    return f"<p class=failed><b>This job failed:</b> {escape(str(verdict.get('reason')))}</p>"


def render_html(report: dict[str, Any], media: list[Media]) -> str:
    cost = report["cost"]
    plan = report["yield"].get("plan") or {}
    cards = [
        ("data", f"{cost['data_s']:.1f} s"),
        ("trajectories", f"{plan.get('accepted', 0)} / {plan.get('requested', 0)}"),
        ("episodes", str(report["yield"]["package"]["episodes"])),
        ("cost", f"{cost['total_h']:.3f} h"),
        ("h per data-h", _fmt(cost["h_per_data_h"])),
    ]
    card_html = "".join(f"<div class=card>{escape(k)}<b>{escape(v)}</b></div>" for k, v in cards)
    title = f"WANDA job {report['job_id']}" + (f": {report['task']}" if report.get("task") else "")
    return (
        f"<!doctype html><html lang=en><head><meta charset=utf-8><title>{escape(title)}</title>"
        f"<style>{_CSS}</style></head><body><h1>{escape(title)}</h1>"
        f"<p class=muted>robots: {escape(', '.join(report.get('robots') or []))}</p>"
        + _verdict_banner(report.get("verdict") or {})
        + f"<div class=cards>{card_html}</div>"
        + _cost_section(cost)
        + _yield_section(report)
        + _robots_section(report.get("by_robot") or {})
        + _cse_section(report["cse"])
        + _completeness_section(report.get("render"))
        + (_datasets_section(report["datasets"]) if report["datasets"] else "")
        + ("<h2>Figures and previews</h2>" + _media(media) if media else "")
        + "<h2>report.json</h2><details><summary>raw</summary><pre>"
        + escape(json.dumps({k: v for k, v in report.items() if k != "figures"}, indent=1))
        + "</pre></details></body></html>"
    )

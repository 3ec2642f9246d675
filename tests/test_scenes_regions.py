"""Region proposers on a synthetic room: the geometric default and the VLM adapter against a local server."""

from __future__ import annotations

import base64
import dataclasses
import json
import logging
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np
import pytest
import trimesh

from services.scenes.regions import (
    GeometricProposer,
    ObjectFootprint,
    PlacementRequest,
    RegionProposalError,
    VLMProposer,
    footprint_of,
    parse_region_answer,
)
from services.scenes.support import SupportSurface, detect_support_surfaces, polygon_area

TABLE_TOP = (1.0, 0.5, 1.2, 0.8, 0.75)  # centre x, y, size x, y, top height
SIDE_TOP = (2.2, -1.5, 0.5, 0.5, 0.60)
STOOL_TOP = (-1.5, -1.5, 0.2, 0.2, 0.45)
SHELF_TOP = (-2.0, 2.5, 1.0, 0.4, 1.60)
OBSTACLE = (1.3, 0.6, 0.2, 0.2, 0.30)  # a box standing on the table: centre x, y, size x, y, height
OPEN_BOX = (0.7, 0.35, 0.2, 0.2, 0.27)  # another, without a bottom, as a reconstruction sees it


def _box(size: tuple[float, float, float], centre: tuple[float, float, float]) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=size)
    b.apply_translation(centre)
    return b


def _top_with_legs(
    top: tuple[float, float, float, float, float], thick: float, leg: float
) -> list[trimesh.Trimesh]:
    cx, cy, sx, sy, h = top
    parts = [_box((sx, sy, thick), (cx, cy, h - thick / 2))]
    for dx in (-1, 1):
        for dy in (-1, 1):
            lx, ly = cx + dx * (sx / 2 - leg), cy + dy * (sy / 2 - leg)
            parts.append(_box((leg, leg, h - thick), (lx, ly, (h - thick) / 2)))
    return parts


def synthetic_scene() -> trimesh.Trimesh:
    """Floor 6x6 m at z=0; table top 1.2x0.8 at 0.75 with legs and two boxes on it; side table at 0.6;
    stool 0.2x0.2 at 0.45; shelf board at 1.6 m. Closed boxes, world frame (z up, metres)."""
    parts = [_box((6.0, 6.0, 0.02), (0.0, 0.0, -0.01))]
    parts += _top_with_legs(TABLE_TOP, 0.04, 0.05)
    parts += _top_with_legs(SIDE_TOP, 0.03, 0.04)
    parts += _top_with_legs(SHELF_TOP, 0.03, 0.04)
    cx, cy, sx, sy, h = STOOL_TOP
    parts += [
        _box((sx, sy, 0.03), (cx, cy, h - 0.015)),
        _box((0.04, 0.04, h - 0.03), (cx, cy, (h - 0.03) / 2)),
    ]
    ox, oy, osx, osy, oh = OBSTACLE
    parts.append(_box((osx, osy, oh), (ox, oy, TABLE_TOP[4] + oh / 2)))
    ox, oy, osx, osy, oh = OPEN_BOX
    parts.append(without_bottom(_box((osx, osy, oh), (ox, oy, TABLE_TOP[4] + oh / 2))))
    return concat(parts)


def concat(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    mesh = trimesh.util.concatenate(parts)
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


def without_bottom(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` without its downward faces (what a reconstruction sees of an object standing somewhere)."""
    return trimesh.Trimesh(mesh.vertices, mesh.faces[mesh.face_normals[:, 2] > -0.9], process=False)


def rect(top: tuple[float, ...]) -> np.ndarray:
    cx, cy, sx, sy = top[:4]
    return np.array(
        [
            [cx - sx / 2, cy - sy / 2],
            [cx + sx / 2, cy - sy / 2],
            [cx + sx / 2, cy + sy / 2],
            [cx - sx / 2, cy + sy / 2],
        ]
    )


def can_mesh() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.033, height=0.12, sections=32)


def bin_mesh() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.15, height=0.35, sections=32)


@pytest.fixture(scope="module")
def surfaces() -> list[SupportSurface]:
    return detect_support_surfaces(synthetic_scene())


def index_at(surfaces: list[SupportSurface], height: float) -> int:
    (i,) = [i for i, s in enumerate(surfaces) if abs(s.height - height) < 1e-6]
    return i


def can_request(source: float = 0.75, instruction: str = "pick up the cola can") -> PlacementRequest:
    return PlacementRequest(
        footprint_of("can", can_mesh(), symmetric=True), source, False, instruction=instruction
    )


def test_footprints_of_can_and_box() -> None:
    can = footprint_of("can", can_mesh(), symmetric=True)
    assert can.bottom_z_obj == pytest.approx(-0.06)
    assert can.height_m == pytest.approx(0.12)
    assert can.radius_m == pytest.approx(0.033)
    assert len(can.polygon_obj) == 32 and polygon_area(can.polygon_obj) > 0  # ccw
    box = footprint_of("box", _box((0.1, 0.06, 0.08), (0.0, 0.0, 0.04)), symmetric=False)
    assert box.bottom_z_obj == pytest.approx(0.0)
    assert polygon_area(box.polygon_obj) == pytest.approx(0.006)
    assert box.radius_m == pytest.approx(np.hypot(0.05, 0.03))
    with pytest.raises(ValueError, match="no area in xy"):
        footprint_of("stick", trimesh.Trimesh([[0, 0, 0], [0, 0, 1], [0, 0, 2]], [[0, 1, 2]]), False)


def test_scene_surfaces_are_the_built_ones(surfaces: list[SupportSurface]) -> None:
    heights = [round(s.height, 4) for s in surfaces]
    assert heights == [0.0, 0.45, 0.6, 0.75, 1.02, 1.05, 1.6]
    assert [s.is_floor for s in surfaces] == [True] + [False] * 6


def test_geometric_can_gets_the_table_then_the_side_table(surfaces: list[SupportSurface]) -> None:
    regions = GeometricProposer().propose(surfaces, can_request())
    table, side = index_at(surfaces, 0.75), index_at(surfaces, 0.60)
    # floor, stool (0.30 below), box tops (0.27, 0.30 above) and shelf (out of reach) are all excluded
    assert [r.id for r in regions] == [f"surface{table}", f"surface{side}"]
    assert [r.score for r in regions] == [1.0, 0.5]
    # usable = outline shrunk by radius 0.033 + margin 0.02: (1.2 - 0.106) x (0.8 - 0.106) = 0.759 m^2
    assert regions[0].why == "table-height surface 0.75 m (source 0.75 m), 0.76 m^2 usable"
    assert regions[1].why == "lower surface 0.60 m (source 0.75 m), 0.16 m^2 usable"  # 0.394^2
    assert regions[0].height == pytest.approx(0.75)
    assert regions[0].area == pytest.approx(0.96)
    assert not regions[0].is_floor
    assert polygon_area(regions[0].polygon) == pytest.approx(0.96)


def test_geometric_bin_on_the_floor_gets_the_floor(surfaces: list[SupportSurface]) -> None:
    bin_fp = footprint_of("bin", bin_mesh(), symmetric=True)
    regions = GeometricProposer().propose(surfaces, PlacementRequest(bin_fp, 0.0, True))
    assert [r.id for r in regions] == ["surface0"]
    assert regions[0].is_floor and regions[0].height == pytest.approx(0.0)
    assert regions[0].why == "floor 0.00 m (the source stood on the floor), 32.04 m^2 usable"  # 5.66^2


def test_geometric_size_reach_and_height_limits(surfaces: list[SupportSurface]) -> None:
    stool, side = index_at(surfaces, 0.45), index_at(surfaces, 0.60)
    # the can fits the 0.2 m stool (0.094^2 m^2 usable), a 0.3 m bin does not
    can_regions = GeometricProposer().propose(surfaces, can_request(source=0.45))
    assert [r.id for r in can_regions] == [f"surface{stool}", f"surface{side}"]
    assert can_regions[0].why == "same-height surface 0.45 m (source 0.45 m), 0.01 m^2 usable"
    bin_fp = footprint_of("bin", bin_mesh(), symmetric=True)
    bin_regions = GeometricProposer().propose(surfaces, PlacementRequest(bin_fp, 0.45, False))
    assert [r.id for r in bin_regions] == [f"surface{side}"]  # 0.5 - 2 * 0.17 = 0.16 m left
    # the shelf at 1.6 m is out of reach, not too far from its own source height
    assert GeometricProposer().propose(surfaces, can_request(source=1.6)) == []
    far = PlacementRequest(can_request().object, 1.6, False, reach_height_m=(0.35, 2.0))
    shelf = GeometricProposer().propose(surfaces, far)
    assert [r.id for r in shelf] == [f"surface{index_at(surfaces, 1.6)}"]
    # a tighter height window drops the side table
    assert len(GeometricProposer(max_height_diff_m=0.1).propose(surfaces, can_request())) == 1
    # the robot's own window (torso headroom): 0.1 m below and 0.31 m above the source height keeps the
    # table (0.75), drops the side table (0.15 below) and lets the box tops (0.27 / 0.30 above) in only
    # when the proposer's own limit allows them
    req = dataclasses.replace(can_request(), height_window_m=(0.1, 0.31))
    assert [r.height for r in GeometricProposer().propose(surfaces, req)] == [pytest.approx(0.75)]
    wide = GeometricProposer(max_height_diff_m=0.35).propose(surfaces, req)
    assert [round(r.height, 2) for r in wide] == [0.75, 1.02, 1.05]
    low = dataclasses.replace(can_request(), height_window_m=(0.2, 0.01))
    assert [round(r.height, 2) for r in GeometricProposer().propose(surfaces, low)] == [0.75, 0.6]


def _surface(poly: np.ndarray, height: float, area: float | None = None) -> SupportSurface:
    hull = polygon_area(poly)
    return SupportSurface(
        height=height,
        polygon=poly,
        area=hull if area is None else area,
        hull_area=hull,
        normal=np.array([0.0, 0.0, 1.0]),
        tilt_deg=0.0,
        max_face_tilt_deg=0.0,
        height_spread=0.0,
        n_faces=2,
        is_floor=False,
        centroid_xy=poly.mean(axis=0),
    )


def test_geometric_ties_go_to_the_larger_surface_and_outlines_are_dropped() -> None:
    small = _surface(rect((0.0, 0.0, 0.5, 0.5)), 0.752)
    large = _surface(rect((2.0, 0.0, 1.0, 1.0)), 0.748)
    outline = _surface(rect((5.0, 0.0, 2.0, 2.0)), 0.75, area=0.8)  # fill 0.2: wall tops around a room
    lower = _surface(rect((9.0, 0.0, 2.0, 2.0)), 0.70)
    regions = GeometricProposer().propose([small, large, outline, lower], can_request())
    assert [r.id for r in regions] == ["surface1", "surface0", "surface3"]


# --- the VLM adapter against a local OpenAI-compatible stand-in ---------------------------------------


@dataclass
class StandIn:
    mode: str = "ok"
    requests: list[dict[str, Any]] = field(default_factory=list)
    headers: list[dict[str, str]] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)


def _malformed(body: Any) -> str | None:
    """Why ``body`` is not a well-formed OpenAI chat request (None when it is)."""
    if not isinstance(body, dict) or not isinstance(body.get("model"), str) or not body["model"]:
        return "model missing"
    msgs = body.get("messages")
    if not isinstance(msgs, list) or not msgs:
        return "messages missing"
    for m in msgs:
        if m.get("role") not in ("system", "user", "assistant") or "content" not in m:
            return f"bad message {m}"
    if msgs[-1]["role"] != "user":
        return "last message is not the user's"
    return None


def _user_text(body: dict[str, Any]) -> str:
    content = body["messages"][-1]["content"]
    return content if isinstance(content, str) else "".join(p.get("text", "") for p in content)


def _handler(state: StandIn) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:  # keep test output clean
            pass

        def _send(self, code: int, payload: bytes, ctype: str = "application/json") -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(payload)))
            self.end_headers()
            self.wfile.write(payload)

        def do_POST(self) -> None:
            state.paths.append(self.path)
            state.headers.append(dict(self.headers))
            raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
            if self.path != "/v1/chat/completions":
                return self._send(404, b'{"error": "not found"}')
            try:
                body = json.loads(raw)
            except json.JSONDecodeError:
                return self._send(400, b'{"error": "not json"}')
            problem = _malformed(body)
            if problem:
                return self._send(400, json.dumps({"error": problem}).encode())
            state.requests.append(body)
            ids = re.findall(r"id (surface\d+):", _user_text(body))
            if state.mode == "500":
                return self._send(500, b"internal error")
            if state.mode == "garbage":
                return self._send(200, b"<html>not a completion</html>", "text/html")
            if state.mode == "slow":
                time.sleep(1.0)
            if state.mode == "prose":
                answer = "I think the table is nice."
            elif state.mode == "unknown":
                answer = json.dumps({"regions": [{"id": "surface99", "reason": "made up"}, {"id": ids[2]}]})
            else:
                answer = (
                    "Here you go:\n```json\n"
                    + json.dumps(
                        {
                            "regions": [
                                {"id": ids[1], "reason": "a can is often found here"},
                                {"id": ids[0], "reason": "also plausible"},
                            ]
                        }
                    )
                    + "\n```"
                )
            completion = {
                "id": "chatcmpl-1",
                "object": "chat.completion",
                "model": body["model"],
                "choices": [
                    {"index": 0, "message": {"role": "assistant", "content": answer}, "finish_reason": "stop"}
                ],
            }
            self._send(200, json.dumps(completion).encode())

    return Handler


@pytest.fixture()
def stand_in() -> Iterator[tuple[str, StandIn]]:
    state = StandIn()
    server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/v1", state
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def test_vlm_ranking_follows_the_answer(
    stand_in: tuple[str, StandIn], surfaces: list[SupportSurface]
) -> None:
    url, state = stand_in
    png = b"\x89PNG\r\n\x1a\nfake-view"
    vlm = VLMProposer(url, "gemini-stand-in", api_key="sk-test", images=[png])
    regions = vlm.propose(surfaces, can_request())
    assert state.paths == ["/v1/chat/completions"]
    body = state.requests[0]
    assert body["model"] == "gemini-stand-in"
    text = _user_text(body)
    assert "pick up the cola can" in text
    # candidates: floor, stool, side table, table, box tops; the shelf (1.6 m) is out of reach
    offered = re.findall(r"id (surface\d+):", text)
    assert offered == [f"surface{index_at(surfaces, h)}" for h in (0.0, 0.45, 0.6, 0.75, 1.02, 1.05)]
    assert "height 0.75 m" in text and "area 0.96 m^2" in text and "centroid (1.00, 0.50) m" in text
    parts = body["messages"][-1]["content"]
    assert base64.b64decode(parts[1]["image_url"]["url"].removeprefix("data:image/png;base64,")) == png
    assert state.headers[0]["Authorization"] == "Bearer sk-test"
    assert [r.id for r in regions] == [offered[1], offered[0]]
    assert [r.score for r in regions] == [1.0, 0.5]
    assert [r.why for r in regions] == ["a can is often found here", "also plausible"]
    stool = surfaces[index_at(surfaces, 0.45)]
    assert regions[0].height == stool.height and np.array_equal(regions[0].polygon, stool.polygon)
    assert regions[1].is_floor


def test_vlm_unknown_ids_are_ignored(stand_in: tuple[str, StandIn], surfaces: list[SupportSurface]) -> None:
    url, state = stand_in
    state.mode = "unknown"
    regions = VLMProposer(url, "m").propose(surfaces, can_request())
    assert [r.id for r in regions] == [f"surface{index_at(surfaces, 0.6)}"]
    assert regions[0].score == 1.0 and regions[0].why == "chosen by the VLM"
    assert isinstance(state.requests[0]["messages"][-1]["content"], str)  # no images: plain text


@pytest.mark.parametrize(
    ("mode", "problem"),
    [("500", "returned HTTP 500"), ("garbage", "no chat completion message"), ("prose", "unparsable answer")],
)
def test_vlm_failures_raise_or_fall_back(
    stand_in: tuple[str, StandIn],
    surfaces: list[SupportSurface],
    mode: str,
    problem: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    url, state = stand_in
    state.mode = mode
    with pytest.raises(RegionProposalError, match=re.escape(f"{url}/chat/completions") + ".*" + problem):
        VLMProposer(url, "m").propose(surfaces, can_request())
    geometric = GeometricProposer()
    with caplog.at_level(logging.WARNING, logger="services.scenes.regions"):
        regions = VLMProposer(url, "m", fallback=geometric).propose(surfaces, can_request())
    assert regions == geometric.propose(surfaces, can_request())
    assert any(problem in rec.getMessage() and "fallback" in rec.getMessage() for rec in caplog.records)


def test_vlm_timeout_and_unreachable(stand_in: tuple[str, StandIn], surfaces: list[SupportSurface]) -> None:
    url, state = stand_in
    state.mode = "slow"
    with pytest.raises(RegionProposalError, match="timed out after 0.2 s"):
        VLMProposer(url, "m", timeout_s=0.2).propose(surfaces, can_request())
    with pytest.raises(RegionProposalError, match="http://127.0.0.1:9/v1/chat/completions failed"):
        VLMProposer("http://127.0.0.1:9/v1", "m", timeout_s=2.0).propose(surfaces, can_request())
    with pytest.raises(RegionProposalError, match="must be an http"):
        VLMProposer("ftp://example", "m")


def test_parse_region_answer_variants() -> None:
    assert parse_region_answer('{"regions": [{"id": "surface2", "reason": "r"}]}') == [("surface2", "r")]
    assert parse_region_answer('Sure. {"regions": ["surface1"]} Done.') == [("surface1", "")]
    fenced = '```JSON\n{"regions": [{"id": "surface3"}, {"nope": 1}]}\n```'
    assert parse_region_answer(fenced) == [("surface3", "")]
    with pytest.raises(ValueError, match="regions"):
        parse_region_answer('{"answer": "surface1"}')


def test_nothing_fits_means_no_request(stand_in: tuple[str, StandIn], surfaces: list[SupportSurface]) -> None:
    url, state = stand_in
    huge = ObjectFootprint("sofa", rect((0, 0, 7.0, 7.0)), 0.0, 1.0, False, 4.95)
    assert VLMProposer(url, "m").propose(surfaces, PlacementRequest(huge, 0.0, True)) == []
    assert state.requests == []

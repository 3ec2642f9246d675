"""Where an object may start a task: region proposers over the scene's support surfaces.

Frames and units: world frame (z up, metres). A :class:`Region` is a support surface chosen for one
object: its height, its xy outline (world, counter-clockwise), a rank score and a human-readable reason.
An :class:`ObjectFootprint` describes the object in its own frame, which is z-up-aligned at the source
(the object stood upright in the demo), so a placement is a yaw about world z plus a translation.

Two proposers share the :class:`RegionProposer` protocol:

* :class:`GeometricProposer`: surfaces that can hold the object (its footprint disc fits inside the
  outline), at a height the robot works at and close to the height it stood at in the demo; floor objects
  go to the floor. Ranked by height difference, then usable area.
* :class:`VLMProposer`: the paper's "Task-Driven Region Selection" through an OpenAI-compatible chat
  endpoint: the task instruction, the object and the candidate surfaces (ids, heights, areas, centroids;
  optionally rendered views) go in, a ranked JSON list of region ids comes out.
"""

from __future__ import annotations

import base64
import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import httpx
import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError
from shapely.geometry import Polygon

from services.scenes.support import SupportSurface

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)


class RegionProposalError(RuntimeError):
    """A region proposer could not answer (bad endpoint, HTTP error, timeout, unparsable answer)."""


@dataclass(frozen=True)
class ObjectFootprint:
    """An object's extent in its own frame (z-up-aligned at the source, metres)."""

    name: str
    polygon_obj: FloatArray  # (K, 2) convex hull of the mesh vertices' xy, counter-clockwise
    bottom_z_obj: float  # lowest vertex z: the object rests on a surface at this level of its frame
    height_m: float
    symmetric: bool  # rotationally symmetric about its z axis: yaw is irrelevant
    radius_m: float  # max xy distance of the hull from the object origin


def footprint_of(name: str, mesh: trimesh.Trimesh, symmetric: bool) -> ObjectFootprint:
    """The footprint of ``mesh`` (vertices in the object frame, z up at the source).

    Raises :class:`ValueError` when the mesh has no xy extent (fewer than 3 non-collinear vertices).
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise ValueError(f"object {name!r}: need (N >= 3, 3) vertices, got {v.shape}")
    try:
        hull = ConvexHull(v[:, :2])
    except QhullError as exc:
        raise ValueError(f"object {name!r}: the mesh has no area in xy (is it z-up?)") from exc
    poly = v[hull.vertices, :2]  # scipy lists 2-D hull vertices counter-clockwise
    return ObjectFootprint(
        name=name,
        polygon_obj=poly,
        bottom_z_obj=float(v[:, 2].min()),
        height_m=float(v[:, 2].max() - v[:, 2].min()),
        symmetric=bool(symmetric),
        radius_m=float(np.linalg.norm(poly, axis=1).max()),
    )


@dataclass(frozen=True)
class Region:
    """A support surface proposed for one object (world frame, metres)."""

    id: str  # "surface<i>": index into the surface list the proposer was given
    height: float
    polygon: FloatArray  # (K, 2) world xy outline, counter-clockwise
    area: float  # triangle area of the surface (m^2)
    is_floor: bool
    score: float  # rank weight, 1 / (1 + rank): 1 for the best region
    why: str  # human-readable reason, shown in reports
    # hole-free outlines (K, 2) the object's centre must stay in; empty: wherever its footprint fits
    centres: tuple[FloatArray, ...] = ()


@dataclass(frozen=True)
class PlacementRequest:
    """What to place: the object, where it stood in the demo, and the task."""

    object: ObjectFootprint
    source_height_m: float  # height of the surface the object stood on in the demo (world z, m)
    source_on_floor: bool
    reach_height_m: tuple[float, float] = (0.35, 1.1)  # support heights the robot can work at
    instruction: str = ""
    # (below, above) the source height (m) that the robot can bring the demo's grasp to (its torso's
    # headroom, see planning.configure.torso_height_windows); None: no such limit
    height_window_m: tuple[float, float] | None = None

    def in_height_window(self, height: float) -> bool:
        if self.height_window_m is None:
            return True
        below, above = self.height_window_m
        return -below <= height - self.source_height_m <= above


class RegionProposer(Protocol):
    def propose(self, surfaces: list[SupportSurface], request: PlacementRequest) -> list[Region]:
        """Regions for ``request.object`` among ``surfaces``, best first; an empty list means nowhere."""
        ...


def surface_id(index: int) -> str:
    """The region id of ``surfaces[index]``."""
    return f"surface{index}"


def usable_area(surface: SupportSurface, clearance_m: float) -> float:
    """Area (m^2) of the surface outline shrunk by ``clearance_m``: where an object centre with that
    footprint radius can stand; 0 when the object does not fit."""
    shrunk = Polygon(surface.polygon).buffer(-clearance_m)
    return 0.0 if shrunk.is_empty else float(shrunk.area)


def _region(surface: SupportSurface, index: int, rank: int, why: str) -> Region:
    return Region(
        id=surface_id(index),
        height=surface.height,
        polygon=np.asarray(surface.polygon, dtype=np.float64),
        area=surface.area,
        is_floor=surface.is_floor,
        score=1.0 / (1.0 + rank),
        why=why,
    )


def _height_words(height: float, source: float) -> str:
    diff = height - source
    if abs(diff) < 0.05:
        return "table-height" if 0.6 <= height <= 0.9 else "same-height"
    return "lower" if diff < 0 else "higher"


@dataclass(frozen=True)
class GeometricProposer:
    """Surfaces that can hold the object, reachable, near the source height; floor objects: the floor.

    Non-floor candidates need a height within ``request.reach_height_m``, within
    ``max_height_diff_m`` of the source height and inside ``request.height_window_m``, ``fill >= 0.5``
    (a solid top, not an outline such as wall tops) and a non-empty outline after shrinking by the
    object's radius + ``min_margin_m``. Ranked by height difference (to the centimetre), then larger
    usable area.
    """

    max_height_diff_m: float = 0.25
    min_margin_m: float = 0.02
    min_fill: float = 0.5

    def propose(self, surfaces: list[SupportSurface], request: PlacementRequest) -> list[Region]:
        """Ranked regions (world frame) for ``request.object``; see the class docstring."""
        clearance = request.object.radius_m + self.min_margin_m
        lo, hi = request.reach_height_m
        ranked: list[tuple[float, float, int, SupportSurface]] = []
        for i, s in enumerate(surfaces):
            if request.source_on_floor != s.is_floor:
                continue
            if not s.is_floor and (
                not lo <= s.height <= hi
                or abs(s.height - request.source_height_m) > self.max_height_diff_m
                or not request.in_height_window(s.height)
                or s.fill < self.min_fill
            ):
                continue
            usable = usable_area(s, clearance)
            if usable <= 0.0:
                continue
            ranked.append((round(abs(s.height - request.source_height_m), 2), -usable, i, s))
        ranked.sort(key=lambda r: r[:3])
        out = []
        for rank, (_, neg_usable, i, s) in enumerate(ranked):
            if s.is_floor:
                why = f"floor {s.height:.2f} m (the source stood on the floor), {-neg_usable:.2f} m^2 usable"
            else:
                why = (
                    f"{_height_words(s.height, request.source_height_m)} surface {s.height:.2f} m "
                    f"(source {request.source_height_m:.2f} m), {-neg_usable:.2f} m^2 usable"
                )
            out.append(_region(s, i, rank, why))
        return out


_SYSTEM_PROMPT = (
    "You choose where objects start a robot manipulation task in a 3D scene. The scene's horizontal "
    "support surfaces were detected on its mesh and are listed with ids; rendered views of the scene may "
    "be attached. Use commonsense about the task and the object: pick the surfaces on which the object "
    "would plausibly be found at the start of the task and where the robot can work with it. Answer with "
    "JSON only."
)


def _candidate_lines(surfaces: list[SupportSurface], indices: list[int], clearance: float) -> list[str]:
    lines = []
    for i in indices:
        s = surfaces[i]
        lo, hi = s.polygon.min(axis=0), s.polygon.max(axis=0)
        kind = "floor" if s.is_floor else "raised surface"
        lines.append(
            f"- id {surface_id(i)}: {kind}, height {s.height:.2f} m, area {s.area:.2f} m^2 "
            f"({usable_area(s, clearance):.2f} m^2 usable for this object), "
            f"centroid ({s.centroid_xy[0]:.2f}, {s.centroid_xy[1]:.2f}) m, "
            f"extent {hi[0] - lo[0]:.2f} x {hi[1] - lo[1]:.2f} m"
        )
    return lines


def region_selection_prompt(
    surfaces: list[SupportSurface],
    indices: list[int],
    request: PlacementRequest,
    top_k: int,
    clearance: float,
) -> str:
    """The user prompt of the task-driven region selection (world frame, metres, z up)."""
    obj = request.object
    source = (
        "on the floor"
        if request.source_on_floor
        else f"on a surface at height {request.source_height_m:.2f} m"
    )
    instruction = request.instruction or f"manipulate the {obj.name}"
    return "\n".join(
        [
            "Task-driven region selection.",
            f"Task instruction: {instruction}",
            f"Object to place: {obj.name} (footprint radius {obj.radius_m:.3f} m, "
            f"height {obj.height_m:.3f} m{', rotationally symmetric' if obj.symmetric else ''}). "
            f"In the demonstration it stood {source}.",
            "Candidate support surfaces (world frame, z up, metres):",
            *_candidate_lines(surfaces, indices, clearance),
            f"Select the top-{top_k} most task-relevant regions for randomizing the initial position of the "
            f"{obj.name}, best first. Use only the ids listed above.",
            'Answer with JSON only, in this form: {"regions": [{"id": "<candidate id>", "reason": '
            '"<one short sentence>"}, ...]}',
        ]
    )


_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.DOTALL | re.IGNORECASE)


def parse_region_answer(text: str) -> list[tuple[str, str]]:
    """``(id, reason)`` pairs from a model answer: JSON, possibly in a ```json fence or wrapped in prose.

    Raises :class:`ValueError` when no ``{"regions": [...]}`` object can be read.
    """
    candidates = [m.group(1) for m in _FENCE.finditer(text)]
    first, last = text.find("{"), text.rfind("}")
    if first >= 0 and last > first:
        candidates.append(text[first : last + 1])
    candidates.append(text)
    for chunk in candidates:
        try:
            data = json.loads(chunk.strip())
        except json.JSONDecodeError:
            continue
        if isinstance(data, dict) and isinstance(data.get("regions"), list):
            out = []
            for item in data["regions"]:
                if isinstance(item, dict) and isinstance(item.get("id"), str | int):
                    out.append((str(item["id"]).strip(), str(item.get("reason", "")).strip()))
                elif isinstance(item, str):
                    out.append((item.strip(), ""))
            return out
    snippet = text[:200].replace("\n", " ")
    raise ValueError(f'no JSON object with a "regions" list in the answer: {snippet!r}')


def _message_text(body: Any) -> str:
    """The first choice's message content of an OpenAI chat completion body."""
    content = body["choices"][0]["message"]["content"]
    if isinstance(content, list):  # content parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise TypeError(f"message content is {type(content).__name__}, not text")
    return content


class VLMProposer:
    """Region selection by a vision-language model behind an OpenAI-compatible chat endpoint.

    Candidates are the surfaces that can hold the object (outline shrunk by its radius + ``min_margin_m``
    non-empty), are not outlines (``fill >= min_fill``, floors excepted) and are the floor or within the
    robot's reach heights; the model ranks them. Only ``POST {base_url}/chat/completions`` is ever
    requested (no redirects, no proxies from the environment). Answers naming unknown ids have those ids
    ignored. An HTTP error, timeout or unparsable answer raises :class:`RegionProposalError`, or, when
    ``fallback`` is set, logs a warning and returns the fallback's proposal.
    """

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        timeout_s: float = 30.0,
        fallback: RegionProposer | None = None,
        *,
        images: Sequence[bytes] = (),
        top_k: int = 3,
        min_margin_m: float = 0.02,
        min_fill: float = 0.5,
    ) -> None:
        url = httpx.URL(base_url.rstrip("/") + "/chat/completions")
        if url.scheme not in ("http", "https") or not url.host:
            raise RegionProposalError(f"VLM base_url must be an http(s) URL, got {base_url!r}")
        if top_k < 1:
            raise RegionProposalError(f"top_k must be >= 1, got {top_k}")
        self.url = str(url)
        self.model = model
        self.api_key = api_key
        self.timeout_s = timeout_s
        self.fallback = fallback
        self.images = list(images)
        self.top_k = top_k
        self.min_margin_m = min_margin_m
        self.min_fill = min_fill

    def candidates(self, surfaces: list[SupportSurface], request: PlacementRequest) -> list[int]:
        """Indices of the surfaces offered to the model (see the class docstring)."""
        clearance = request.object.radius_m + self.min_margin_m
        lo, hi = request.reach_height_m
        return [
            i
            for i, s in enumerate(surfaces)
            if (
                s.is_floor
                or (lo <= s.height <= hi and request.in_height_window(s.height) and s.fill >= self.min_fill)
            )
            and usable_area(s, clearance) > 0.0
        ]

    def request_body(
        self,
        surfaces: list[SupportSurface],
        indices: list[int],
        request: PlacementRequest,
        images: Sequence[bytes],
    ) -> dict[str, Any]:
        """The chat-completions JSON body: system + user message, PNG views as base64 data URLs."""
        text = region_selection_prompt(
            surfaces, indices, request, self.top_k, request.object.radius_m + self.min_margin_m
        )
        content: str | list[dict[str, Any]] = text
        if images:
            content = [{"type": "text", "text": text}] + [
                {
                    "type": "image_url",
                    "image_url": {"url": "data:image/png;base64," + base64.b64encode(png).decode("ascii")},
                }
                for png in images
            ]
        return {
            "model": self.model,
            "messages": [
                {"role": "system", "content": _SYSTEM_PROMPT},
                {"role": "user", "content": content},
            ],
            "temperature": 0,
        }

    def propose(self, surfaces: list[SupportSurface], request: PlacementRequest) -> list[Region]:
        """Ranked regions (world frame) chosen by the model, with the constructor's images."""
        return self.propose_with_images(surfaces, request, self.images)

    def propose_with_images(
        self, surfaces: list[SupportSurface], request: PlacementRequest, images: Sequence[bytes]
    ) -> list[Region]:
        """Like :meth:`propose`, attaching ``images`` (PNG bytes: rendered views of the scene)."""
        indices = self.candidates(surfaces, request)
        if not indices:
            return []
        try:
            answer = self._ask(self.request_body(surfaces, indices, request, images))
        except RegionProposalError as exc:
            if self.fallback is None:
                raise
            log.warning("%s; using the fallback proposer %s", exc, type(self.fallback).__name__)
            return self.fallback.propose(surfaces, request)
        by_id = {surface_id(i): i for i in indices}
        out: list[Region] = []
        seen: set[str] = set()
        for rid, reason in answer:
            if rid not in by_id:
                log.warning("VLM at %s named region %r, which is not a candidate; ignored", self.url, rid)
                continue
            if rid in seen:
                continue
            seen.add(rid)
            out.append(_region(surfaces[by_id[rid]], by_id[rid], len(out), reason or "chosen by the VLM"))
            if len(out) == self.top_k:
                break
        return out

    def _ask(self, body: dict[str, Any]) -> list[tuple[str, str]]:
        headers = {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}
        try:
            with httpx.Client(timeout=self.timeout_s, follow_redirects=False, trust_env=False) as client:
                resp = client.post(self.url, json=body, headers=headers)
        except httpx.TimeoutException as exc:
            raise RegionProposalError(
                f"VLM request to {self.url} timed out after {self.timeout_s} s"
            ) from exc
        except httpx.HTTPError as exc:
            raise RegionProposalError(f"VLM request to {self.url} failed: {exc}") from exc
        if resp.status_code != 200:
            raise RegionProposalError(
                f"VLM request to {self.url} returned HTTP {resp.status_code}: {resp.text[:200]!r}"
            )
        try:
            text = _message_text(resp.json())
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise RegionProposalError(
                f"VLM at {self.url} returned no chat completion message: {resp.text[:200]!r}"
            ) from exc
        try:
            return parse_region_answer(text)
        except ValueError as exc:
            raise RegionProposalError(f"VLM at {self.url} gave an unparsable answer: {exc}") from exc

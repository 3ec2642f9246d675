"""Fuzzing the HTTP API: schemathesis over /openapi.json, plus hypothesis properties for uploads.

Every operation of the schema is exercised (positive and negative examples, bounded by
``MAX_EXAMPLES``) with a valid bearer key; the only check is ``not_a_server_error``: whatever a client
sends, the API answers 2xx/4xx, never 5xx. Uploads get extra hand-written properties, because generated
multipart/binary bodies rarely look like archives: random bytes, random bytes behind archive magic
numbers, and valid archives with random byte flips.
"""

from __future__ import annotations

import io
import tarfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error

from tests.bundle_factory import make_bundle
from tests.conftest import ApiHarness, embedded_settings

MAX_EXAMPLES = 30
FUZZ_SETTINGS = settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)


@pytest.fixture(scope="module")
def fuzz_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiHarness]:
    h = ApiHarness(embedded_settings(tmp_path_factory.mktemp("fuzz") / "home", max_upload_bytes=1 << 20))
    yield h
    h.close()


@pytest.fixture(scope="module")
def api_schema(fuzz_api: ApiHarness) -> Any:
    return schemathesis.openapi.from_asgi("/openapi.json", fuzz_api.app)


# Every operation of /openapi.json (test_operations_are_all_listed keeps this in sync). Listed statically,
# not through ``schemathesis.pytest.from_fixture``: its lazy loader sets ``request.node._nodeid``, which
# pytest 9 no longer has (AttributeError), and a schema loaded at import would start an app at collection.
OPERATIONS = [
    ("POST", "/v1/demos"),
    ("GET", "/v1/demos"),
    ("GET", "/v1/demos/{demo_id}"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs"),
    ("GET", "/v1/jobs/{job_id}"),
    ("POST", "/v1/jobs/{job_id}/cancel"),
    ("POST", "/v1/jobs/{job_id}/retry"),
    ("GET", "/v1/jobs/{job_id}/artifacts"),
    ("GET", "/v1/jobs/{job_id}/shards"),
    ("GET", "/v1/jobs/{job_id}/events"),
    ("GET", "/healthz"),
    ("GET", "/metrics"),
    ("GET", "/v1/blobs/{key}"),
]


def test_operations_are_all_listed(api_schema: Any) -> None:
    listed = {(op.ok().method.upper(), op.ok().path) for op in api_schema.get_all_operations()}
    assert listed == set(OPERATIONS)


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
@pytest.mark.parametrize(("method", "path"), OPERATIONS)
def test_no_server_errors(fuzz_api: ApiHarness, api_schema: Any, method: str, path: str, mode: Any) -> None:
    operation = api_schema[path][method]

    @FUZZ_SETTINGS
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case: Any) -> None:
        case.call_and_validate(headers=fuzz_api.headers, checks=[not_a_server_error])

    try:
        run()
    except Unsatisfiable:
        # e.g. GET /healthz, or a lone unconstrained string path parameter: nothing violates the schema
        assert mode == GenerationMode.NEGATIVE
        pytest.skip("the schema of this operation admits no negative (schema-violating) input")


# ---- hand-written upload properties ----------------------------------------------------------

MAGIC = [b"", b"\x1f\x8b\x08", b"PK\x03\x04", b"PK\x05\x06", b"BZh9", b"\xfd7zXZ\x00"]


def _tar_header_prefix(body: bytes) -> bytes:
    """Random bytes with a ustar magic at offset 257, so they are taken for a tar."""
    block = bytearray(body.ljust(512, b"\0")[:512])
    block[257:262] = b"ustar"
    return bytes(block) + body[512:]


def _post(h: ApiHarness, data: bytes, multipart: bool) -> int:
    if multipart:
        r = h.client.post("/v1/demos", files={"file": ("x.tgz", data)}, headers=h.headers)
    else:
        hdrs = {**h.headers, "Content-Type": "application/octet-stream"}
        r = h.client.post("/v1/demos", content=data, headers=hdrs)
    return r.status_code


@FUZZ_SETTINGS
@given(
    magic=st.sampled_from(MAGIC),
    body=st.binary(min_size=0, max_size=4096),
    as_tar=st.booleans(),
    multipart=st.booleans(),
)
def test_random_upload_bytes_are_4xx(
    fuzz_api: ApiHarness, magic: bytes, body: bytes, as_tar: bool, multipart: bool
) -> None:
    data = _tar_header_prefix(magic + body) if as_tar and not magic else magic + body
    code = _post(fuzz_api, data, multipart)
    assert 400 <= code < 500, (code, data[:64])


@FUZZ_SETTINGS
@given(
    ctype=st.one_of(
        st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=60),
        st.sampled_from(
            [
                "multipart/form-data; boundary=",
                'multipart/form-data; boundary=""',
                "multipart/form-data; boundary=a; boundary=b",
                'application/zip; x="unterminated',
            ]
        ),
    ),
    body=st.binary(max_size=512),
)
def test_random_content_types_are_4xx(fuzz_api: ApiHarness, ctype: str, body: bytes) -> None:
    hdrs = {**fuzz_api.headers, "Content-Type": ctype}
    r = fuzz_api.client.post("/v1/demos", content=body, headers=hdrs)
    assert 400 <= r.status_code < 500, (r.status_code, ctype, r.text[:200])


@pytest.fixture(scope="module")
def archives(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    fb = make_bundle(tmp_path_factory.mktemp("fuzz_bundle") / "bundle", n_frames=6)
    out: dict[str, bytes] = {}
    for mode, name in (("w:gz", "tgz"), ("w", "tar")):
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode=mode) as tf:  # type: ignore[call-overload]
            tf.add(fb.path, arcname="bundle")
        out[name] = buf.getvalue()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(Path(fb.path).rglob("*")):
            if p.is_file():
                zf.write(p, f"bundle/{p.relative_to(fb.path).as_posix()}")
    out["zip"] = buf.getvalue()
    return out


@FUZZ_SETTINGS
@given(
    kind=st.sampled_from(["tgz", "tar", "zip"]),
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=8),
    cut=st.one_of(st.none(), st.floats(0.05, 1.0)),
)
def test_damaged_archives_are_never_5xx(
    fuzz_api: ApiHarness,
    archives: dict[str, bytes],
    kind: str,
    flips: list[tuple[float, int]],
    cut: float | None,
) -> None:
    data = bytearray(archives[kind])
    for where, xor in flips:
        data[int(where * len(data))] ^= xor
    if cut is not None:
        data = data[: max(1, int(cut * len(data)))]
    code = _post(fuzz_api, bytes(data), multipart=False)
    assert code in (200, 201) or 400 <= code < 500, code

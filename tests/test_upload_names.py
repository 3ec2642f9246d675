"""Upload problems name the archive as the user sent it, never the server's temp file."""

from __future__ import annotations

import io
import zipfile

import pytest

from api.routes.demos import display_name
from tests.conftest import ApiHarness


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        (None, "upload"),
        ("", "upload"),
        ("demo.tar.gz", "demo.tar.gz"),
        ("../../etc/passwd", "passwd"),
        ("C:\\Users\\me\\b.zip", "b.zip"),
        ("..", "upload"),
        ("a\x00b.zip", "ab.zip"),
    ],
)
def test_display_name_is_one_safe_component(given: str | None, expected: str) -> None:
    assert display_name(given) == expected


def test_problem_names_the_uploaded_file(api: ApiHarness) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("../evil.txt", "x")
    r = api.client.post("/v1/demos", files={"file": ("my_demo.zip", buf.getvalue())}, headers=api.headers)
    assert r.status_code == 422, r.text
    wheres = [e["where"] for e in r.json()["errors"]]
    assert any(w.startswith("my_demo.zip") for w in wheres), wheres
    assert not any("upload-" in w or ".archive" in w for w in wheres), wheres

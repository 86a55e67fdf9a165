"""Routes of the API beyond the service's own: offline docs, the token check, behaviour import.

* ``/docs`` and ``/redoc`` reference only same-origin files, and each is served (no CDN).
* ``GET /api/sessions/{sid}/role``: no token -> watcher, the coach token -> coach, another
  token -> 403, an unknown session -> 404.
* ``POST /api/behaviours`` imports an exported document as a new behaviour; every refused
  document names its problem and adds nothing.
"""

from __future__ import annotations

import json
import re
from urllib.parse import urljoin, urlparse

import httpx
import pytest

from tests.support.stack import auth

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_are_served_from_local_files(planar3_session, page):
    st = planar3_session[0]
    r = httpx.get(st.api_url + page, timeout=10)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", r.text)
    refs += re.findall(r"""url:\s*['"]([^'"]+)['"]""", r.text)  # Swagger UI's OpenAPI document
    assert len(refs) >= 2, r.text
    assert not re.search(r"https?://", r.text), "the page names another origin"
    for ref in refs:
        url = urljoin(st.api_url + page, ref)
        assert urlparse(url).netloc == urlparse(st.api_url).netloc, ref
        got = httpx.get(url, timeout=60)
        assert got.status_code == 200 and got.content, (ref, got.status_code)


def test_role_of_a_token(planar3_session):
    st, sid, token, c = planar3_session
    base = f"{st.api_url}/api/sessions/{sid}/role"
    r = httpx.get(base, timeout=10)
    assert r.status_code == 200 and r.json()["role"] == "watcher" and "no coach token" in r.json()["reason"]
    r = httpx.get(base, headers=auth(token), timeout=10)
    assert r.status_code == 200 and r.json()["role"] == "coach"
    r = httpx.get(base, headers=auth("not-the-token"), timeout=10)
    assert r.status_code == 403 and "token" in r.json()["detail"].lower()
    r = httpx.get(f"{st.api_url}/api/sessions/s-0000000000/role", headers=auth(token), timeout=10)
    assert r.status_code == 404 and "unknown session" in r.json()["detail"]


def _document(c, sid) -> dict:
    saved = c.post(f"/api/sessions/{sid}/behaviours", json={"name": "to export"})
    assert saved.status_code == 201, saved.text
    r = c.get(f"/api/behaviours/{saved.json()['id']}/export")
    assert r.status_code == 200
    return r.json()


def test_import_an_exported_behaviour(planar3_session):
    st, sid, token, c = planar3_session
    doc = _document(c, sid)
    before = len(httpx.get(f"{st.api_url}/api/behaviours", timeout=10).json())
    r = httpx.post(f"{st.api_url}/api/behaviours", json=doc, timeout=30)  # no token: behaviours are global
    assert r.status_code == 201, r.text
    new = r.json()
    assert new["id"] != doc["id"] and new["name"] == doc["name"] and new["robot_model"] == doc["robot"]["model"]
    got = httpx.get(f"{st.api_url}/api/behaviours/{new['id']}", timeout=10).json()
    assert got["weights"] == doc["weights"]
    assert len(httpx.get(f"{st.api_url}/api/behaviours", timeout=10).json()) == before + 1


def test_refused_imports_name_the_problem_and_add_nothing(planar3_session):
    st, sid, token, c = planar3_session
    doc = _document(c, sid)
    rows, kernels = len(doc["weights"]), len(doc["weights"][0])
    cases = [
        ("another format", {**doc, "format": "something.else"}, 422, "format"),
        ("another version", {**doc, "v": 2}, 422, "v"),
        ("rows != n_joints", {**doc, "weights": doc["weights"][:-1]}, 422, "rows"),
        ("row != n_kernels", {**doc, "weights": [r[:-1] for r in doc["weights"]]}, 422, "n_kernels"),
        ("too many kernels", {**doc, "n_kernels": 1001, "weights": [[0.0] * 1001] * rows}, 422, "1000"),
        ("huge weight", {**doc, "weights": [[1e7] * kernels] * rows}, 422, "less than or equal"),
        ("no name", {k: v for k, v in doc.items() if k != "name"}, 422, "name"),
        ("not an object", [doc], 422, ""),
        # strict, as every request: no string or boolean for a number, no float for an integer,
        # no unknown field
        ("weights as strings", {**doc, "weights": [[str(w) for w in r] for r in doc["weights"]]}, 422, "valid number"),
        ("weights as booleans", {**doc, "weights": [[True] * kernels] * rows}, 422, "valid number"),
        ("n_joints as a string", {**doc, "robot": {**doc["robot"], "n_joints": str(rows)}}, 422, "valid integer"),
        ("n_kernels as a float", {**doc, "n_kernels": float(kernels)}, 422, "valid integer"),
        ("unknown field", {**doc, "extra": 1}, 422, "extra"),
        ("unknown robot field", {**doc, "robot": {**doc["robot"], "urdf": "x"}}, 422, "robot.urdf"),
    ]
    before = httpx.get(f"{st.api_url}/api/behaviours", timeout=10).json()
    for name, body, status, fragment in cases:
        r = httpx.post(f"{st.api_url}/api/behaviours", json=body, timeout=30)
        assert r.status_code == status and fragment in r.json()["detail"], (name, r.status_code, r.text)
    raw = json.dumps(doc).replace(str(doc["weights"][0][0]), "NaN", 1).encode()
    r = httpx.post(f"{st.api_url}/api/behaviours", content=raw, timeout=30)
    assert r.status_code in (400, 422) and "NaN" in r.json()["detail"], r.text
    big = json.dumps({**doc, "provenance": {"pad": "x" * (1 << 20)}}).encode()
    r = httpx.post(f"{st.api_url}/api/behaviours", content=big, timeout=30)
    assert r.status_code == 413 and "too large" in r.json()["detail"]
    # under the limit as sent, over it with the numbers written out in full (1e5 is 100000.0)
    short = json.dumps({**doc, "provenance": {"x": []}}).encode()
    short = short.replace(b'"x": []', b'"x": [' + b",".join([b"1e5"] * 250_000) + b"]")
    assert len(short) < (1 << 20)
    r = httpx.post(f"{st.api_url}/api/behaviours", content=short, timeout=30)
    assert r.status_code == 413 and "1e5 as 100000.0" in r.json()["detail"], r.text[:300]
    # accepted as sent, but its export would not fit a reply: refused, not stored unreadable
    # (the export and the details carry a new id and ``imported_from`` besides the document)
    pad = (1 << 20) - len(json.dumps({**doc, "id": "x" * 64, "provenance": {"x": ""}}, separators=(",", ":"))) - 80
    near = json.dumps({**doc, "id": "x" * 64, "provenance": {"x": "a" * pad}}, separators=(",", ":")).encode()
    assert len(near) < (1 << 20)
    r = httpx.post(f"{st.api_url}/api/behaviours", content=near, timeout=30)
    assert r.status_code == 413 and "when exported" in r.json()["detail"], r.text[:300]
    assert httpx.get(f"{st.api_url}/api/behaviours", timeout=10).json() == before

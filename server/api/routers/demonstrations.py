"""``/api/robots/{rid}/demonstrations``: a robot's demonstrations (upload, record, list, get, delete).

An upload is a CSV or NPZ file (``multipart/form-data``, field ``file``: the formats
``--demo`` reads, at most ``UPLOAD_LIMIT_BYTES``) or a JSON ``DemonstrationUpload``. The API
reads a file itself (``load_demonstration``: a malformed file is a 422 here) and sends its
samples to the service, which checks them again, extracts the frequency and the periods and
stores them. One RPC carries at most ``MAX_DEMO_VALUES`` numbers: a longer file is averaged
over blocks of ``k`` samples (``decimated: k`` in the answer; at 500 Hz a 7-joint recording
longer than 20 s gives k = 2, still 250 samples per second, far more than the 12 harmonics
of the pattern need).
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import tempfile

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from pydantic import ValidationError

from server.api.routers.common import ERRORS, GatewayDep
from server.api.schemas import Deleted, DemonstrationDetail, DemonstrationOut
from server.wire.protocol import (
    MAX_DEMO_SAMPLES,
    MAX_DEMO_VALUES,
    DemonstrationRecord,
    DemonstrationUpload,
    ProtocolError,
    parse_json,
    validation_message,
)

router = APIRouter(prefix="/api/robots", tags=["demonstrations"], responses=ERRORS)

#: Largest uploaded file (the whole multipart body), bytes.
UPLOAD_LIMIT_BYTES = 8 << 20
_UPLOAD_PATH = re.compile(r"^/api/robots/[^/]+/demonstrations/?$")
_FILE_TYPES = (".csv", ".txt", ".npz")


def is_upload(scope) -> bool:
    """A multipart file upload to the demonstrations route (the body-limit middleware lets it
    through up to ``UPLOAD_LIMIT_BYTES`` instead of parsing it as JSON)."""
    if scope.get("method") != "POST" or not _UPLOAD_PATH.match(scope.get("path", "")):
        return False
    ctype = dict(scope.get("headers", [])).get(b"content-type", b"")
    return ctype.lower().startswith(b"multipart/form-data")


def fit_for_rpc(time_s: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Average blocks of ``k`` samples so that at most ``MAX_DEMO_VALUES`` numbers remain; ``k``."""
    n_samples, n_joints = positions.shape
    limit = min(MAX_DEMO_SAMPLES, MAX_DEMO_VALUES // (n_joints + 1))
    k = max(1, math.ceil(n_samples / limit))
    if k > 1:
        m = (n_samples // k) * k
        time_s = time_s[:m].reshape(-1, k).mean(axis=1)
        positions = positions[:m].reshape(-1, k, n_joints).mean(axis=1)
    return time_s, positions, k


async def _robot(gw, rid: str) -> dict:
    for entry in await gw.result("robots.list"):
        if entry.get("robot_id") == rid and entry.get("joint_names"):
            return entry
    raise HTTPException(404, f"robot {rid} is not on the fabric (or its joints are not known yet: retry)")


def _joints_field(text) -> list[str] | None:
    if text is None or not str(text).strip():
        return None
    return [j for j in re.split(r"[,\s]+", str(text).strip()) if j]


def _frequency_field(text) -> float | None:
    if text is None or not str(text).strip():
        return None
    try:
        f = float(text)
    except ValueError:
        raise HTTPException(422, f"frequency_hz must be a number of Hz, got {str(text)[:40]!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise HTTPException(422, f"frequency_hz must be a positive number of Hz, got {text!r}")
    return f


def _read_file(data: bytes, filename: str, robot: dict, frequency_hz, joints) -> tuple[np.ndarray, np.ndarray]:
    """Samples of an uploaded CSV / NPZ file (``load_demonstration``: uniform, time from 0)."""
    from server.models.demos import DemonstrationError, load_demonstration

    ext = os.path.splitext(filename or "")[1].lower()
    if ext not in _FILE_TYPES:
        raise HTTPException(
            422, f"file {filename!r}: use a .csv (time, q1 ... qn per line) or an .npz (arrays time, positions) file"
        )
    with tempfile.TemporaryDirectory(prefix="dmp-coach-upload-") as tmp:
        path = os.path.join(tmp, f"upload{ext}")
        with open(path, "wb") as f:
            f.write(data)
        names = list(robot["joint_names"])
        try:
            demo = load_demonstration(
                path,
                int(robot["n_joints"]),
                frequency_hz,
                joint_names=names,
                active=[names.index(j) for j in joints if j in names] if joints else None,
            )
        except DemonstrationError as exc:
            raise HTTPException(422, str(exc).replace(path, filename)) from None
    return demo.time, demo.positions


async def _upload_body(request: Request, rid: str, gw) -> tuple[dict, int]:
    """The ``DemonstrationUpload`` body of a multipart or JSON upload, and its decimation."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        try:
            body = DemonstrationUpload.model_validate(parse_json(await request.body()))
        except ProtocolError as exc:
            raise HTTPException(exc.status, str(exc)) from None
        except ValidationError as exc:
            raise HTTPException(422, validation_message(exc)) from None
        return body.model_dump(exclude_none=True), 1
    async with request.form(max_files=1, max_fields=8) as form:
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise HTTPException(422, "multipart upload needs a file field 'file' (CSV or NPZ)")
        data, filename = await upload.read(), upload.filename or ""
        fields = {k: form.get(k) for k in ("frequency_hz", "joints", "name")}
    robot = await _robot(gw, rid)
    frequency, joints = _frequency_field(fields["frequency_hz"]), _joints_field(fields["joints"])
    joints = joints or robot.get("active_joints")
    t, q = await asyncio.to_thread(_read_file, data, filename, robot, frequency, joints)
    t, q, k = fit_for_rpc(t, q)
    name = str(fields["name"] or os.path.splitext(os.path.basename(filename or "upload"))[0])[:200]
    body = {"time": np.round(t, 6).tolist(), "positions": np.round(q, 7).tolist(), "name": name or "upload"}
    if frequency is not None:
        body["frequency_hz"] = frequency
    if joints:
        body["joints"] = list(joints)
    return body, k


_UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "CSV (time, q1 ... qn) or NPZ (time, positions)",
                        },
                        "frequency_hz": {"type": "number", "description": "if known; otherwise extracted"},
                        "joints": {
                            "type": "string",
                            "description": "comma-separated names of the joints that take part",
                        },
                        "name": {"type": "string"},
                    },
                }
            },
            "application/json": {"schema": DemonstrationUpload.model_json_schema()},
        },
    }
}


@router.post("/{rid}/demonstrations", status_code=201, response_model=DemonstrationOut, openapi_extra=_UPLOAD_DOC)
async def upload_demonstration(rid: str, request: Request, gw: GatewayDep):
    """Store a demonstration for robot ``rid``: a CSV or NPZ file (multipart, at most 8 MiB) or
    JSON samples. At least 2 whole periods; joints not in ``joints`` may stay still."""
    body, k = await _upload_body(request, rid, gw)
    return await gw.result("demonstration.create", {"robot_id": rid, "body": body, "decimated": k})


@router.post("/{rid}/demonstrations/record", status_code=201, response_model=DemonstrationOut)
async def record_demonstration(rid: str, body: DemonstrationRecord, gw: GatewayDep):
    """Record the live robot's joint states for ``duration_s`` (2-120 s; move the arm by hand, or
    let a simulated robot replay), then store them as a demonstration. Answers when done."""
    return await gw.result(
        "demonstration.record",
        {"robot_id": rid, "body": body.model_dump(exclude_none=True)},
        timeout=body.duration_s + 60.0,
    )


@router.get("/{rid}/demonstrations", response_model=list[DemonstrationOut])
async def list_demonstrations(rid: str, gw: GatewayDep):
    """The demonstrations made on robot ``rid`` or for its model."""
    return await gw.result("demonstration.list", {"robot_id": rid})


@router.get("/{rid}/demonstrations/{did}", response_model=DemonstrationDetail)
async def get_demonstration(rid: str, did: str, gw: GatewayDep):
    """One demonstration with its samples (every ``plot_step``-th, at most 2000) for a plot."""
    return await gw.result("demonstration.get", {"robot_id": rid, "demonstration_id": did})


@router.delete("/{rid}/demonstrations/{did}", response_model=Deleted)
async def delete_demonstration(rid: str, did: str, gw: GatewayDep):
    """Delete a demonstration (409 while a session learns from it)."""
    return await gw.result("demonstration.delete", {"robot_id": rid, "demonstration_id": did})

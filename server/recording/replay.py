"""Read the gestures of a recording and stream them to a session at their recorded times.

Two kinds of file (``docs/protocol.md``, "Recordings (MCAP)"):

* a **session recording** (:mod:`server.recording.recorder`): channel ``/coach/gesture``,
  every gesture as the service received it (point, skeleton, release);
* a **plain skeleton recording** (the dashboard's "record my gestures", or any tool): channel
  ``/coach/skeleton``, message encoding ``json``, messages
  ``{"joints": {"left_shoulder": [x, y, z], "left_elbow": ..., "left_wrist": ...,
  "right_shoulder": ..., "right_elbow": ..., "right_wrist": ...}}`` in metres in the sensor
  frame, log time = capture time. Each becomes the protocol's skeleton gesture
  ``{"kind": "skeleton", "left": {"wrist", "elbow"}, "right": {...}}`` (an arm needs its wrist
  and elbow; shoulders are not used by eq. 18-21). A message with no complete arm (tracking
  lost) becomes a release.

:func:`read_gestures` validates the whole file before anything is sent and raises
:class:`ReplayError` with a one-line message naming the problem. :func:`replay` sends them,
timed relative to the first gesture and scaled by ``1 / speed``; gestures that fall due
together go in one batch. Each replayed gesture carries ``seq`` = its position in the replay
(1, 2, ...), so the session's ``gesture_seq`` tells how far the replay has got.
"""

from __future__ import annotations

import http.client
import json
import math
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.reader import make_reader

from server.recording import channels
from server.wire.protocol import MAX_GESTURES, ProtocolError, decode_gesture, parse_json


class ReplayError(ValueError):
    """A file that cannot be replayed, or a session that refuses the replay (one-line message)."""


@dataclass(frozen=True)
class TimedGesture:
    """A gesture (protocol JSON, no ``seq``) and its log time, ns."""

    log_time: int
    gesture: dict
    topic: str


def _point(value, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != 3:
        raise ReplayError(f"{where} must be [x, y, z], got {json.dumps(value)[:60]}")
    out = []
    for i, c in enumerate(value):
        if isinstance(c, bool) or not isinstance(c, (int, float)):
            raise ReplayError(f"{where}[{i}] is not a number: {json.dumps(c)[:40]}")
        if not math.isfinite(c):
            raise ReplayError(f"{where}[{i}] is not finite ({c})")
        out.append(float(c))
    return out


def skeleton_to_gesture(message) -> dict:
    """The protocol gesture of one plain skeleton message ``{"joints": {...}}``.

    Raises
    ------
    ReplayError
        No ``joints`` object, a joint that is not three finite numbers, an arm with a wrist but
        no elbow (or the reverse), a zero-length forearm.
    """
    if not isinstance(message, dict) or not isinstance(message.get("joints"), dict):
        raise ReplayError('expected {"joints": {"left_wrist": [x, y, z], ...}}')
    joints = message["joints"]
    unknown = sorted(set(joints) - set(channels.SKELETON_JOINTS))
    if unknown:
        raise ReplayError(f"unknown joint {unknown[0]!r} (joints are {', '.join(channels.SKELETON_JOINTS)})")
    points = {name: _point(value, f"joints.{name}") for name, value in joints.items() if value is not None}
    gesture: dict = {"kind": "skeleton"}
    for side in ("left", "right"):
        wrist, elbow = points.get(f"{side}_wrist"), points.get(f"{side}_elbow")
        if (wrist is None) != (elbow is None):
            have, missing = ("wrist", "elbow") if elbow is None else ("elbow", "wrist")
            raise ReplayError(f"joints.{side}_{have} without joints.{side}_{missing}")
        if wrist is None:
            continue
        if math.dist(wrist, elbow) < 1e-9:
            raise ReplayError(f"the {side} forearm has zero length (wrist = elbow)")
        gesture[side] = {"wrist": wrist, "elbow": elbow}
    if "left" not in gesture and "right" not in gesture:
        return {"kind": "release"}
    return gesture


def _mcap_problem(exc: Exception) -> str:
    if isinstance(exc, InvalidMagic):
        return "it does not start with the MCAP magic bytes"
    if isinstance(exc, (EndOfFile, EOFError)):
        return "it ends in the middle of a record (truncated?)"
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _session_gesture(message) -> dict:
    if not isinstance(message, dict):
        raise ReplayError("expected a gesture object")
    try:
        gesture = decode_gesture({k: v for k, v in message.items() if k != "source"})
    except ProtocolError as exc:
        raise ReplayError(str(exc)) from None
    out = gesture.model_dump(mode="json", exclude_none=True)
    out.pop("seq", None)
    return out


def read_gestures(path: str | Path) -> list[TimedGesture]:
    """Every gesture of a session recording or plain skeleton recording, in log-time order.

    Raises
    ------
    ReplayError
        Not a readable MCAP file, no gesture channel, a channel that is not JSON, a message
        that is not valid JSON or not a valid gesture (non-finite coordinates included), no
        gesture at all.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise ReplayError(f"cannot open {path}: {exc.strerror or exc}") from None
    gestures: list[TimedGesture] = []
    with f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except Exception as exc:
            raise ReplayError(f"{path} is not a valid MCAP file: {_mcap_problem(exc)}") from None
        if summary is not None:
            topics = sorted({c.topic for c in summary.channels.values()})
            if not set(topics) & set(channels.GESTURE_CHANNELS):
                raise ReplayError(
                    f"{path} has no gesture channel ({' or '.join(channels.GESTURE_CHANNELS)}); "
                    f"its channels: {', '.join(topics) or 'none'}"
                )
        index = 0
        try:
            for _, channel, message in reader.iter_messages(topics=list(channels.GESTURE_CHANNELS)):
                index += 1
                where = f"{path}: message {index} on {channel.topic} (log time {message.log_time} ns)"
                if channel.message_encoding != channels.MESSAGE_ENCODING:
                    raise ReplayError(
                        f"{path}: channel {channel.topic} has message encoding "
                        f"{channel.message_encoding!r}, expected 'json'"
                    )
                try:
                    obj = parse_json(message.data)
                except ProtocolError as exc:
                    raise ReplayError(f"{where}: {exc}") from None
                try:
                    gesture = skeleton_to_gesture(obj) if channel.topic == channels.SKELETON else _session_gesture(obj)
                except ReplayError as exc:
                    raise ReplayError(f"{where}: {exc}") from None
                gestures.append(TimedGesture(int(message.log_time), gesture, channel.topic))
        except ReplayError:
            raise
        except Exception as exc:
            raise ReplayError(
                f"{path} is not a valid MCAP file (after {index} gesture messages): {_mcap_problem(exc)}"
            ) from None
    if not gestures:
        raise ReplayError(f"{path} has no gestures on {' or '.join(channels.GESTURE_CHANNELS)}")
    gestures.sort(key=lambda g: g.log_time)  # stable: equal times keep the file's order
    return gestures


def replay(
    gestures: Sequence[TimedGesture],
    send: Callable[[list[dict]], None],
    *,
    speed: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    release_at_end: bool = True,
) -> int:
    """Send ``gestures`` at their recorded times (relative to the first, divided by ``speed``).

    The schedule is absolute (``start + (t_k - t_0) / speed``, never re-based): when sending
    falls behind, every gesture already due goes in the next batch, in order. Each gesture is
    sent with ``seq`` = its 1-based position. With ``release_at_end`` a release follows the
    last gesture unless it is one. Returns the number of gestures sent.
    """
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise ReplayError(f"speed must be a finite number > 0, got {speed!r}")
    if not gestures:
        return 0
    t0 = gestures[0].log_time
    due = [(g.log_time - t0) / 1e9 / speed for g in gestures]
    start = clock()
    i, n = 0, len(gestures)
    while i < n:
        now = clock() - start
        if due[i] > now:
            sleep(due[i] - now)
            continue
        batch = []
        while i < n and due[i] <= now and len(batch) < MAX_GESTURES:
            batch.append({**gestures[i].gesture, "seq": i + 1})
            i += 1
        send(batch)
    if release_at_end and gestures[-1].gesture.get("kind") != "release":
        send([{"kind": "release", "seq": n + 1}])
    return n


class RestSender:
    """Posts gesture batches to ``POST /api/sessions/{sid}/gestures`` over one keep-alive connection."""

    def __init__(self, api: str, session_id: str, token: str, timeout: float = 10.0):
        try:
            url = urllib.parse.urlsplit(api)
            port = url.port  # raises for a port out of 0-65535
        except ValueError as exc:
            raise ReplayError(f"--api must be an http(s) URL like http://127.0.0.1:8000, got {api!r}: {exc}") from None
        if url.scheme not in ("http", "https") or not url.hostname:
            raise ReplayError(f"--api must be an http(s) URL like http://127.0.0.1:8000, got {api!r}")
        # it goes into a header: visible ASCII only (a coach token is URL-safe base64); not echoed
        if not token or not all("!" <= ch <= "~" for ch in token):
            raise ReplayError(
                "--token must be the session's coach token: visible ASCII characters, no spaces or line breaks"
            )
        self.api = api.rstrip("/")
        self._conn_args = (url.hostname, port, timeout)
        self._https = url.scheme == "https"
        self._base = url.path.rstrip("/")
        self.session_id = session_id
        self._headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        self._conn = None

    def _connect(self):
        host, port, timeout = self._conn_args
        cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
        return cls(host, port, timeout=timeout)

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None):
        """``(status, parsed JSON or text)``; one reconnect if the kept-alive connection broke."""
        for attempt in (0, 1):
            if self._conn is None:
                self._conn = self._connect()
            try:
                self._conn.request(method, self._base + path, body=body, headers=headers or {})
                resp = self._conn.getresponse()
                raw = resp.read()
                break
            except (ConnectionError, http.client.HTTPException, OSError) as exc:
                self.close()
                if attempt:
                    raise ReplayError(f"cannot reach the API at {self.api}: {exc}") from None
        try:
            data = json.loads(raw)
        except ValueError:
            data = raw.decode("utf-8", "replace")
        return resp.status, data

    def check_session(self) -> dict:
        """The session's state (``ReplayError`` if the API does not know it)."""
        status, data = self.request("GET", f"/api/sessions/{urllib.parse.quote(self.session_id)}")
        if status != 200:
            raise ReplayError(f"session {self.session_id}: {status} {_detail(data)}")
        return data

    def __call__(self, batch: list[dict]) -> None:
        body = json.dumps({"gestures": batch}, allow_nan=False).encode("utf-8")
        status, data = self.request(
            "POST", f"/api/sessions/{urllib.parse.quote(self.session_id)}/gestures", body, self._headers
        )
        if status != 200:
            raise ReplayError(f"the API refused gesture {batch[0].get('seq')}: {status} {_detail(data)}")

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass
            self._conn = None


def _detail(data) -> str:
    if isinstance(data, dict) and "detail" in data:
        return str(data["detail"])
    return str(data)[:200]

"""How a payload crosses: ``ProtocolError``, strict JSON decoding and encoding, the RPC envelope.

Raw payloads larger than ``MAX_PAYLOAD_BYTES`` are refused before parsing, and JSON ``NaN`` /
``Infinity`` literals, which Python's ``json`` module accepts, are refused as well.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, Field, TypeAdapter, ValidationError

from server.wire.operations import OPERATION_NAMES
from server.wire.schema import MAX_PAYLOAD_BYTES, OutputModel, RequestModel, Token, version_field


class ProtocolError(ValueError):
    """A refusal, with the HTTP-like ``status`` every door answers it with: the one error type
    of a payload or request that cannot be accepted (too large, not JSON, NaN, invalid schema,
    ...) and of an operation the service refuses (unknown session, wrong token, "stop coaching
    first", ...). The RPC replies with ``status``, the API's HTTP and WebSocket doors pass it on.

    400 for a payload that is not (UTF-8, size-capped) JSON at all, 422 (the default) for
    JSON that is not valid input; 401 / 403 / 404 / 409 / 503 for refused operations.
    """

    def __init__(self, message: str, status: int = 422):
        super().__init__(message)
        self.status = int(status)


# =============================================================================================
# RPC (queryable ``coach/service/<sid>/rpc``)
# =============================================================================================

#: The operations of the table in ``server.wire.operations`` (one row per op).
RpcOp = Literal[OPERATION_NAMES]  # type: ignore[valid-type]


class RpcRequest(RequestModel):
    """One RPC: ``op`` with ``args``; ``token`` is the session's coach token for changing ops."""

    v: Literal[1] = version_field()
    op: RpcOp
    token: Token | None = None
    args: dict[str, Any] = Field(default_factory=dict)


class RpcReply(OutputModel):
    """The answer to one RPC; ``status`` is an HTTP status the API passes on."""

    v: Literal[1] = version_field()
    ok: bool
    status: int
    result: Any = None
    error: str | None = None


# =============================================================================================
# Encoding helpers
# =============================================================================================


def _reject_constant(name: str):
    raise ProtocolError(f"{name} is not a valid JSON number")


def parse_json(data: bytes | bytearray | memoryview | str) -> Any:
    """Strict JSON: size-capped, UTF-8, no ``NaN`` / ``Infinity`` literals."""
    if isinstance(data, str):
        if len(data) > MAX_PAYLOAD_BYTES:  # a str has at least as many bytes as characters
            raise ProtocolError(
                f"payload of {len(data)} characters exceeds the limit of {MAX_PAYLOAD_BYTES} bytes", 400
            )
        text = data
        size = len(data.encode("utf-8", errors="surrogatepass"))
    else:
        size = len(data)
        if size > MAX_PAYLOAD_BYTES:
            raise ProtocolError(f"payload of {size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES} bytes", 400)
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"payload is not UTF-8: {exc}", 400) from None
    if size > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"payload of {size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES} bytes", 400)
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError(f"malformed JSON: {exc}", 400) from None


def validation_message(exc: ValidationError) -> str:
    """A short human-readable summary of a pydantic validation error."""
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(body)"
        parts.append(f"{loc}: {err.get('msg')}")
    more = len(exc.errors()) - 5
    if more > 0:
        parts.append(f"... and {more} more")
    return "; ".join(parts)


def decode(model: type[BaseModel] | TypeAdapter, data: bytes | bytearray | memoryview | str | dict):
    """Parse ``data`` (raw JSON or an already-parsed object) into ``model``; raise ``ProtocolError``."""
    obj = data if isinstance(data, (dict, list)) else parse_json(data)
    try:
        if isinstance(model, TypeAdapter):
            return model.validate_python(obj)
        return model.model_validate(obj)
    except ValidationError as exc:
        raise ProtocolError(validation_message(exc)) from None


def encode(payload: BaseModel) -> bytes:
    """Compact JSON bytes of a schema instance."""
    return payload.model_dump_json().encode("utf-8")


def dumps(obj: Any) -> bytes:
    """Compact strict JSON bytes of a plain object (raises on NaN)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


__all__ = [
    "ProtocolError",
    "RpcOp",
    "RpcRequest",
    "RpcReply",
    "parse_json",
    "validation_message",
    "decode",
    "encode",
    "dumps",
]

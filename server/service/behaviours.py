"""Saved behaviours: save a session's weights, export them as a document, import one back.

A behaviour is the learned weights of one robot model, with the parameters and the history
(provenance: session, steps, gesture log) that produced them; it is kept in the store and can
be loaded into any session of the same model (an undoable step).
"""

from __future__ import annotations

import secrets
import time
from collections import Counter
from dataclasses import asdict

import numpy as np
from pydantic import ValidationError

from server.store import BehaviourRow
from server.wire import keys
from server.wire.protocol import (
    MAX_PAYLOAD_BYTES,
    BehaviourDocument,
    ProtocolError,
    RpcReply,
    encode,
    validation_message,
)

DOCUMENT_FORMAT = "dmp-coach.behaviour"


def new_id(prefix: str) -> str:
    return f"{prefix}-{secrets.token_hex(5)}"


class Behaviours:
    """The behaviours of a service's store (``get``, ``save``, ``document``, ``import_document``)."""

    def __init__(self, store, service_id: str):
        self.store = store
        self.service_id = service_id

    def get(self, bid) -> BehaviourRow:
        b = self.store.behaviour(bid) if isinstance(bid, str) and keys.valid_id(bid) else None
        if b is None:
            raise ProtocolError(f"unknown behaviour {bid!r}", 404)
        return b

    @staticmethod
    def weights_for(b: BehaviourRow, model: str, shape: tuple) -> np.ndarray:
        """A behaviour's weights for a session of robot ``model`` with weights of ``shape``
        (409 if they do not fit: another model, another shape, not finite)."""
        if b.robot_model != model:
            raise ProtocolError(f"behaviour {b.id} is for robot model {b.robot_model}, the session's is {model}", 409)
        w = np.asarray(b.weights, dtype=float)
        if w.shape != tuple(shape) or not np.all(np.isfinite(w)):
            raise ProtocolError(
                f"behaviour {b.id} has weights of shape {w.shape} (finite "
                f"{bool(np.all(np.isfinite(w)))}), expected finite weights of shape {tuple(shape)}",
                409,
            )
        return w

    def save(self, s, name: str) -> dict:
        """Save session ``s``'s current behaviour under ``name``."""
        with s.lock:
            weights = s.steps.playing_weights()
            steps = [st.public() for st in s.steps.steps]
            counts = {k: v for k, v in s.runtime.counters.items() if k.startswith("gestures")}
            in_progress = s.steps.coaching != "off"
            base = s.steps.behaviour_id
        gesture_log = {"counts": counts, "steps": len(steps)}
        by_source_hand: Counter = Counter()
        for st in steps:
            by_source_hand.update(st["summary"].get("gestures") or {})
        if by_source_hand:
            gesture_log["by_source_hand"] = dict(by_source_hand)
        row = BehaviourRow(
            id=new_id("b"),
            name=name,
            robot_model=s.model,
            n_joints=s.n_joints,
            n_kernels=int(weights.shape[1]),
            weights=weights.tolist(),
            parameters=asdict(s.engine_parameters),
            provenance={
                "session_id": s.id,
                "robot_id": s.robot_id,
                "robot_model": s.model,
                "service_id": self.service_id,
                "base_behaviour_id": base,
                "saved_during_coaching": in_progress,
                "steps": steps,
                "gesture_log": gesture_log,
            },
            created_at=time.time(),
        )
        self.store.add_behaviour(row)
        return {**row.summary(), "provenance": row.provenance}

    @staticmethod
    def document(b: BehaviourRow) -> dict:
        """The export format of a behaviour (self-contained JSON)."""
        return {
            "format": DOCUMENT_FORMAT,
            "v": 1,
            "id": b.id,
            "name": b.name,
            "created_at": b.created_at,
            "robot": {"model": b.robot_model, "n_joints": b.n_joints},
            "n_kernels": b.n_kernels,
            "weights": b.weights,
            "parameters": b.parameters,
            "provenance": b.provenance,
        }

    def import_document(self, body) -> dict:
        """Save an exported behaviour document as a new behaviour (new id, provenance kept)."""
        if not isinstance(body, dict):
            raise ProtocolError("the request body must be an exported behaviour document (a JSON object)", 422)
        try:
            doc = BehaviourDocument.model_validate(body)
        except ValidationError as exc:
            raise ProtocolError(validation_message(exc), 422) from None
        provenance = dict(doc.provenance or {})
        provenance["imported_from"] = {"id": doc.id, "created_at": doc.created_at}
        row = BehaviourRow(
            id=new_id("b"),
            name=doc.name,
            robot_model=doc.robot.model,
            n_joints=doc.robot.n_joints,
            n_kernels=doc.n_kernels,
            weights=[list(r) for r in doc.weights],
            parameters=dict(doc.parameters or {}),
            provenance=provenance,
            created_at=time.time(),
        )
        # Stored, it must still fit a reply: its export and its details (``behaviour.get``) are
        # larger than the document imported (a new id, ``imported_from``, numbers re-encoded).
        size = max(
            len(encode(RpcReply(ok=True, status=200, result=form)))
            for form in (
                self.document(row),
                {**row.summary(), "weights": row.weights, "parameters": row.parameters, "provenance": row.provenance},
            )
        )
        if size > MAX_PAYLOAD_BYTES:
            raise ProtocolError(
                f"the imported behaviour would be {size} bytes when exported, above the limit of "
                f"{MAX_PAYLOAD_BYTES} bytes: make its provenance or parameters smaller",
                413,
            )
        self.store.add_behaviour(row)
        return {**row.summary(), "provenance": row.provenance}

"""Every payload on the Zenoh fabric, the RPC envelope and the RPC / REST request models.

The public face of the wire's schemas: every other package imports them from here (the modules
of ``server.wire`` import each other's names directly). Versioned pydantic v2 schemas (field
``v`` = schema version, currently 1), so the robot sim, the service, the API and any other
client share a single definition of each thing (documented with examples in ``docs/protocol.md``).

Validation lives in the schemas, not in the callers:

* every float is finite (``allow_inf_nan=False``; JSON ``NaN`` / ``Infinity`` literals, which
  Python's ``json`` module accepts, are refused as well) and bounded in magnitude;
* every list has bounded length (and the right one where the schema knows it: points are 2-D or
  3-D, ``RobotInfo`` arrays are ``n_joints`` long, ``q`` and ``qd`` have equal length);
* raw payloads larger than ``MAX_PAYLOAD_BYTES`` are refused before parsing.

Dimension checks that need a robot model (``len(q) == n_joints`` of a given robot, the task
dimension of a point gesture) are done by the receiver (``check_task_vector`` for points).

Where each part is defined:

- ``schema``: the version, the bounds (``MAX_ABS``, ``MAX_JOINTS``, ...), the field types and bases
- ``envelope``: ``ProtocolError``, strict JSON ``decode`` / ``encode``, ``RpcRequest`` / ``RpcReply``
- ``robot_payloads``: ``StatePayload``, ``CommandPayload``, ``RobotInfo``, ``RobotLink``
- ``gestures``: point, skeleton and release gestures, ``decode_gesture``, ``check_task_vector``
- ``session_payloads``: ``RobotStatus``, ``TelemetryPayload``, ``SessionState``
- ``request_models``: ``SessionCreate``, ``GestureBatch``, ``BehaviourDocument``, ... (REST == RPC)
"""

# The public face: each module's ``__all__``, re-exported as it is.
from server.wire import envelope, gestures, request_models, robot_payloads, schema, session_payloads
from server.wire.envelope import *  # noqa: F403
from server.wire.gestures import *  # noqa: F403
from server.wire.request_models import *  # noqa: F403
from server.wire.robot_payloads import *  # noqa: F403
from server.wire.schema import *  # noqa: F403
from server.wire.session_payloads import *  # noqa: F403

__all__ = [
    *schema.__all__,
    *envelope.__all__,
    *robot_payloads.__all__,
    *gestures.__all__,
    *session_payloads.__all__,
    *request_models.__all__,
]

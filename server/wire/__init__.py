"""The wire contract: what crosses the Zenoh fabric, shared by the service, the API and the
simulator (which import nothing else of each other).

- ``keys``: the key space (``coach/robot/<rid>/...``, ``coach/service/<sid>/rpc``, liveliness)
- ``protocol``: every payload's pydantic schema, with its version ``v`` (the public face of
  ``schema``, ``envelope``, ``robot_payloads``, ``gestures``, ``session_payloads``,
  ``request_models``)
- ``fabric``: opening zenoh sessions and routers (endpoints, credentials, scouting off; the
  public face of ``fabric_config``, ``fabric_sessions``, ``senders``)

Other packages import the schemas from ``protocol`` and the fabric from ``fabric``; the modules of
``server.wire`` import each other's names from the module that defines them.

Documented for users in ``docs/protocol.md``.
"""

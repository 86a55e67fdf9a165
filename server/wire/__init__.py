"""The wire contract: what crosses the Zenoh fabric, shared by the service, the API and the
simulator (which import nothing else of each other).

- ``keys``: the key space (``coach/robot/<rid>/...``, ``coach/service/<sid>/rpc``, liveliness)
- ``protocol``: every payload's pydantic schema, with its version ``v``
- ``fabric``: opening zenoh sessions and routers (endpoints, credentials, scouting off)

Documented for users in ``docs/protocol.md``.
"""

"""The Zenoh fabric: configurations with explicit endpoints, sessions, the in-process router.

The public face of the fabric: every other package imports these names from here (the modules
of ``server.wire`` import each other's names directly). Every process of dmp-coach opens its
session through here, so all share one policy (docs/security.md):

* explicit endpoints only (``connect`` for clients, ``listen`` for the router);
* multicast scouting off (nothing is discovered on the LAN by accident);
* usrpwd authentication (``user`` / ``password``; the router takes a dictionary) and the
  router's access control list (``server.wire.acl``), which ``dmp-coach up`` turns on;
* optional TLS with mutual authentication (``Tls``: a CA, this host's certificate and key);
* a process started before its router waits for it (``open_session(..., wait=True)``), but a
  router that is there and refuses the credentials is an error at once (``FabricAuthError``).

Where each part is defined:

- ``fabric_config``: ``Tls``, ``client_config``, ``router_config``, ``split_endpoints``
- ``fabric_sessions``: ``open_session``, ``wait_for_router``, ``open_router``, ``run_router``, ...
- ``senders``: who sent a sample or reply (``source_zid``, ...), ``ServiceInstances``
"""

# The public face: each module's ``__all__``, re-exported as it is.
from server.wire import fabric_config, fabric_sessions, senders
from server.wire.fabric_config import *  # noqa: F403
from server.wire.fabric_sessions import *  # noqa: F403
from server.wire.senders import *  # noqa: F403

__all__ = [*fabric_config.__all__, *fabric_sessions.__all__, *senders.__all__]

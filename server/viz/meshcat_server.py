"""A Meshcat server bound to one interface (127.0.0.1 by default).

meshcat-python's ``ZMQWebSocketBridge`` binds its ZMQ socket to ``host`` but starts the tornado
web server with ``app.listen(port)``, i.e. on every interface. This module runs the same
bridge with the web server bound to ``host`` too, as a child process of the viewer:

    python -m server.viz.meshcat_server --host 127.0.0.1 [--port 7000] [--zmq-port 6000]

The ZMQ socket the viewer's owner talks to is bound to 127.0.0.1 in any case.
It prints ``zmq_url=...`` and ``web_url=...`` (one line each) on stdout, then serves until it
is terminated or its parent process goes away (so a SIGKILLed service leaves no orphan).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys


def _make_bridge(host: str, port: int | None, zmq_port: int | None, zmq_host: str = "127.0.0.1"):
    from meshcat.servers import zmqserver

    class LoopbackBridge(zmqserver.ZMQWebSocketBridge):
        """The stock bridge with ``listen(port, address=host)`` instead of all interfaces,
        and its ZMQ socket (used only by the viewer's owner, on the same machine) on
        ``zmq_host`` whatever ``host`` is."""

        def setup_zmq(self, url):
            method, _, rest = url.partition("://")
            return super().setup_zmq(f"{method}://{zmq_host}:{rest.rsplit(':', 1)[-1]}")

        def make_app(self):
            app = super().make_app()
            listen = app.listen

            def listen_on_host(p, **kwargs):
                kwargs.setdefault("address", self.host)
                return listen(p, **kwargs)

            app.listen = listen_on_host
            return app

    zmq_url = None
    if zmq_port is not None:
        zmq_url = f"tcp://{zmq_host}:{zmq_port}"
    return LoopbackBridge(zmq_url=zmq_url, host=host, port=port)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=None, help="web port (default: first free from 7000)")
    parser.add_argument("--zmq-port", type=int, default=None, help="ZMQ port (default: first free from 6000)")
    parser.add_argument("--zmq-host", default="127.0.0.1", help="ZMQ bind address (the viewer's owner only)")
    args = parser.parse_args(argv)
    from server.realtime.priority import reset_priority

    reset_priority()  # started by a service thread at real-time priority: do not keep it

    import asyncio

    import tornado.ioloop

    aloop = asyncio.new_event_loop()
    asyncio.set_event_loop(aloop)
    try:
        bridge = _make_bridge(args.host, args.port, args.zmq_port, args.zmq_host)
    except Exception as exc:  # port in use, bad host...
        print(f"error={exc}", flush=True)
        return 1
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    # Nothing else goes to stdout: the parent stops reading it.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)

    parent = os.getppid()
    loop = tornado.ioloop.IOLoop.current()

    def watch_parent():
        if os.getppid() != parent:
            loop.stop()

    tornado.ioloop.PeriodicCallback(watch_parent, 500).start()

    for sig in (signal.SIGTERM, signal.SIGINT):
        aloop.add_signal_handler(sig, loop.stop)
    try:
        bridge.run()
    finally:
        try:
            bridge.zmq_socket.close(linger=0)
        except Exception:
            pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Meshcat drawing: one viewer per coaching session (``SessionViewer``), bound to 127.0.0.1."""

from server.viz.viewer import SessionViewer, start_meshcat_server

__all__ = ["SessionViewer", "start_meshcat_server"]

"""Shared test helpers (``tests.support.stack.Stack``: the processes of a test on loopback)."""

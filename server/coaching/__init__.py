"""The coaching engine: pure numerics, no I/O (paper eq. 1-21)."""

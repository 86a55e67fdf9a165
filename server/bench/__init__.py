"""Benchmarks (`dmp-coach bench ...`): each prints JSON figures (medians), never asserts them."""

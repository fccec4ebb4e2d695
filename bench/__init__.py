"""Benchmarks: `make bench` measures the stack against its physical limits (see README.md)."""

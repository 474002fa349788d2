"""Benchmarks: ``python -m psp.bench <name> [options]`` (see ``psp.bench.__main__.BENCHMARKS``)."""

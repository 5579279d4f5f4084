"""Benchmarks and studies: each prints a table and writes JSON and a plot (see :mod:`.common`)."""

"""Speed and memory benchmarks: each prints a table and writes JSON and a plot
(:mod:`examples.harness`). The paper's claims are measured in :mod:`examples.studies`."""

"""The paper's claims at this machine's scale: each study prints a table and writes JSON and a
plot (:mod:`examples.harness`); :mod:`.claims` is the registry that the README's claims table is
checked against. Speed and memory are measured apart, in :mod:`examples.benchmarks`."""

"""Examples: the full policy and the benchmark studies."""

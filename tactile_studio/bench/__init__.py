"""Benchmarks: the simulated rig's speed here; the paper's Table 1 in a later issue."""

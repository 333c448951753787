"""Emulated hosts and the emulated device loop used by the demo, the tests and the benchmarks."""

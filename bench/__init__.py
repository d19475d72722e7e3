"""Benchmarks behind `facecast bench ...`: they print JSON and never assert timings."""

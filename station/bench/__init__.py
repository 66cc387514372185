"""Benchmarks: `station bench NAME` prints a table for people and, with --json PATH,
writes the same figures as JSON (keys named by the issue that asked for the benchmark)."""

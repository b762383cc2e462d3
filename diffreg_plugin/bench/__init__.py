"""Offline benchmarks."""

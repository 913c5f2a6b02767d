"""Headless benchmarks: the full loop, reward learning alone, SAC update cost."""

"""The app's benchmarks (label load, prefetch, render, serve); each prints numbers and writes JSON."""

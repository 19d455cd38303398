"""Benchmark harness: datasets in the shared-data layout, pair protocols, geodesic error, reports."""

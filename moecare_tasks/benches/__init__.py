"""Benchmarks behind `moecare bench ...`: each returns rows of figures named with units."""

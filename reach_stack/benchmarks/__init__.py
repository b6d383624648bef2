"""Benchmarks behind `reach-stack bench NAME`: each module here defines `register(subparsers)`."""

"""Plumbing both command lines and every file format share: user errors, atomic outputs, input checks,
progress lines, signals, the CLI runner, the npz and MCAP containers with their size caps, hashing and
the code version. The bottom layer: it imports nothing else of ours (tests/test_architecture.py)."""

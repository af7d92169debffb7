"""Benchmarks: programs that print a table and write JSON (``ssg bench X --json PATH``), never timed tests."""

"""Tiny stages for the framework tests (not part of the pipeline)."""

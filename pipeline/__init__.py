"""Spectral Human pipeline framework: stages, config, content-addressed cache, runner, CLI."""

CACHE_VERSION = 1

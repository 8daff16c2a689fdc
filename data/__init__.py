"""Datasets: adapters that turn a dataset spec into samples, and the bundled ``synthetic`` set."""

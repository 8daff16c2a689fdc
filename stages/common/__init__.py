"""Kernels shared by several stages (renderer)."""

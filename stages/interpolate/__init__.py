"""Stage ``interpolate``: close the side gap of the holed body with regular strips (paper §3.3, Figure 6)."""

"""Stage ``stitch``: front/back depth maps -> the holed body (paper §3.2)."""

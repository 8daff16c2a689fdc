"""Stage ``evaluate``: Chamfer, P2S and normal-image error as ICON / ECON report CAPE (DESIGN §4).

``metrics`` holds the pure kernels, ``stage`` the stage wrapper, ``pictures`` the per-sample
pictures and ``report`` the per-dataset report (``build_report``).
"""

"""The ``complete`` stage: manifold-harmonic completion with Laplacian editing (paper §3.3).

Modules
-------
laplacian   cotangent stiffness ``L`` and lumped mass ``M`` (eqs. 4-5), mesh helpers
harmonics   manifold harmonics ``L phi = lambda M phi``: exact band-by-band shift-invert and a
            fast Chebyshev band-limited projection that never forms the eigenvectors (eq. 6)
editing     Laplacian editing of the interpolated set p with hard anchors (eq. 7), bulge test
poisson     the screened-Poisson baseline (pymeshlab)
stage       the stage wrapper: variants ours / linear / direct / poisson
"""

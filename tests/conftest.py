"""Test-wide settings: one BLAS thread per test process (tests are small; oversubscription on a
loaded 2-core machine costs far more than it gains), off-screen VTK without a shader cache."""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
os.environ.setdefault("MESA_SHADER_CACHE_DISABLE", "true")

import os

# numpy/scipy BLAS threads fight torch's on a 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# (no torch.set_flush_denormal here: production never sets it, so the tests must not depend on it)

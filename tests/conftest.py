import os

# numpy/scipy BLAS threads fight torch's on a 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import torch

torch.set_flush_denormal(True)

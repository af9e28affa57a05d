"""The `topside` command line: one module per group of commands."""

import os

# One BLAS thread per process, set before numpy loads OpenBLAS: the measurer's and the
# predictor's matrices are small, and OpenBLAS's second thread spun beside the first for
# nothing (the pattern fit of a blurred marker: 65 ms of CPU for 33 ms of wall time with two,
# 31 and 31 with one). Each camera has its own worker process; the box has two cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

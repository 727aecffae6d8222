"""nsres services: master, archive and worker, thin shells around ``common`` over Zenoh.

Every service process is one thread of numerical work per core it is given: torch is set to
one thread where a service starts, and numpy's OpenBLAS is set to one here, before anything
loads numpy (``OPENBLAS_NUM_THREADS``, unless the environment already sets it). With its
default of one thread per core, two workers on 2 cores each spun two BLAS threads over the
other's core: the float64 logits of an uncertified action took 3.8 ms instead of 1.0 ms.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

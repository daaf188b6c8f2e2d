"""volseg: point-cloud segmentation by volumetric Laplace–Beltrami eigenfunctions.

The numerical core (this package) knows nothing of HTTP or Celery; ``service``
(FastAPI) and ``worker`` (Celery) are thin adapters over :mod:`volseg.pipeline`.
"""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

"""The light client, as the server's project has always named it: ``davenport_client``.

Its code lives in one place, the ``davenport-client`` distribution (``client/``, which
``pip install ./client`` installs alone, with httpx as its one dependency); this module
only re-exports it, so ``from service.client import Client`` and
``from davenport_client import Client`` are the same class. This project's own install
(``pip install -e .``) provides ``davenport_client`` too.
"""

from davenport_client import *  # noqa: F403
from davenport_client import __all__ as __all__

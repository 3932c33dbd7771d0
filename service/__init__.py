"""HTTP service for the Davenport chained-rotation policies (server: ``service.app``).

This package's ``__init__`` imports nothing heavy, so ``service.client`` can be
used where neither torch nor MuJoCo is installed. It only sets a default for
``MUJOCO_GL``: MuJoCo reads it once, when first imported, and every server
module imports the trainer (and so MuJoCo) after this runs; headless EGL is
what the server renders videos with.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

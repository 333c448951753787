"""GL execution of encoder bundles: a headless EGL context and the pass executor.

PyOpenGL picks its windowing platform at first import, so importing this package selects EGL
unless the user chose a platform already.
"""

import logging
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# PyOpenGL logs at INFO that its optional C accelerator is absent; that is not news to users.
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)

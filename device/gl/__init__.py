"""GL execution of encoder bundles: a headless EGL context and the pass executor.

PyOpenGL picks its windowing platform at first import, so importing this package selects EGL
unless the user chose a platform already.
"""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

"""How many GL objects a context holds, asked of the driver: for a soak's leak check.

GLES has no call that lists a context's objects, but each kind has a query for one name
(``glIsTexture``, ``glIsFramebuffer``, ...), true once the name has been bound or created and
until it is deleted. Mesa hands out names from its per-context hash tables
(``_mesa_HashFindFreeKeyBlock``, ``src/mesa/main/hash.c``): older releases one past the highest
key in use, current ones the lowest free ids. Either way a leaked object's name lies just above
the names in use, unless many objects were deleted in between. `count_gl_objects` asks about
every name from 1 to the highest one known plus a margin: what the caller created, and anything
else made in the context since.
"""

from __future__ import annotations

from typing import Any

#: the query per kind; shaders and programs share one name space, each counted by its own query
GL_OBJECT_QUERIES = {"textures": "glIsTexture", "framebuffers": "glIsFramebuffer",
                     "renderbuffers": "glIsRenderbuffer", "buffers": "glIsBuffer",
                     "programs": "glIsProgram", "shaders": "glIsShader"}
#: names above the highest known one that are asked about too
PROBE_MARGIN = 64


def count_gl_objects(gl: Any, highest_known: int, margin: int = PROBE_MARGIN) -> dict[str, int]:
    """Live objects of each kind among the names 1 .. ``highest_known + margin`` of the current
    context (``gl``: PyOpenGL's GLES2 module)."""
    top = max(int(highest_known), 0) + margin
    counts = {}
    for kind, query in GL_OBJECT_QUERIES.items():
        is_object = getattr(gl, query)
        counts[kind] = sum(1 for name in range(1, top + 1) if is_object(name))
    return counts

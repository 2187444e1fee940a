"""Points moved into a local frame: ``p − origin`` in float64, stored as float32 or float64
(``kdd_warp._frame.local``): one launch, the origin a launch argument (no copy to the device)."""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def to_local(points: wp.array(dtype=Any), origin: wp.vec3d, out: wp.array(dtype=Any)):
    """``out[i] = points[i] − origin``, subtracted in float64 and rounded once to ``out``'s type."""
    i = wp.tid()
    out[i] = type(out[i])(wp.vec3d(points[i]) - origin)


OVERLOADS = {(source, target): wp.overload(to_local, {"points": wp.array(dtype=source), "origin": wp.vec3d,
                                                       "out": wp.array(dtype=target)})
             for source in (wp.vec3f, wp.vec3d) for target in (wp.vec3f, wp.vec3d)}  # by (input, output) type

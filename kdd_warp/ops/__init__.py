"""torch ops over Warp kernels: one op per module, checks at the boundary."""

"""The TCKDD pyramid's neighbour tables at fixed capacities (``kdd_warp.models.padded``): kernels launched over a level
buffer's capacity that read the level's point count on the device, so one captured graph serves every sweep that
fits.

A level's supports are bucketed into :class:`~kdd_warp.kernels.cellgrid.CellGrid` s (cells of the search radius: the
level's own, and the next level's for the pooling rows) in the level's local frame (``p − origin`` in float64,
rounded once to float32; the origin is the box centre that ``ops.neighbors`` takes, so the distances are its
distances); rows past the count go to bucket ``mask + 1``, past every real one, so ``starts[mask + 1]`` is the
count. A query keeps the nearest ``H`` supports within the radius (ties by the lower row) in a thread-local
max-heap, the half radius first (a dense neighbourhood holds ``H`` there already), and writes its row ascending,
padded with the support capacity: ``ops.neighbors.radius_search``'s rows. Distinct cells of a box may share a
bucket: a point counts only in the visit of its own cell.
"""

import warp as wp

from .cellgrid import CellGrid, bucket_of, cell_coord
from .hashgrid import before32

wp.set_module_options({"enable_backward": False})


@wp.func
def is_finite(p: wp.vec3) -> bool:
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.kernel
def local_buckets(points: wp.array(dtype=wp.vec3), count: wp.array(dtype=wp.int64), origin: wp.array(dtype=wp.vec3d),
                  inv_cell: float, mask: int, local: wp.array(dtype=wp.vec3), buckets: wp.array(dtype=wp.int32)):
    """Row ``i`` in the local frame and its bucket (``mask + 1`` past the count, or where it is not finite: a NaN
    cell would have no bucket to loop over)."""
    i = wp.tid()
    p = wp.vec3(wp.vec3d(points[i]) - origin[0])
    local[i] = p
    b = mask + 1
    if wp.int64(i) < count[0] and is_finite(p):
        b = bucket_of(cell_coord(p[0], inv_cell), cell_coord(p[1], inv_cell), cell_coord(p[2], inv_cell), mask)
    buckets[i] = b


@wp.func
def in_cell(p: wp.vec3, x: int, y: int, z: int, inv_cell: float) -> bool:
    """Whether ``p`` lies in cell ``(x, y, z)``: a bucket may hold several cells of one box, each point counts in its
    own cell's visit only."""
    return (cell_coord(p[0], inv_cell) == x and cell_coord(p[1], inv_cell) == y
            and cell_coord(p[2], inv_cell) == z)


def radius_rows_kernel(capacity: int):
    """The query kernel for rows of at most ``capacity`` neighbours (its heap's size)."""
    Dists = wp.types.vector(length=capacity, dtype=float)
    Ids = wp.types.vector(length=capacity, dtype=wp.int32)

    @wp.kernel
    def radius_rows(grid: CellGrid, queries: wp.array(dtype=wp.vec3), order: wp.array(dtype=wp.int32),
                    count: wp.array(dtype=wp.int64), origin: wp.array(dtype=wp.vec3d), radius: float, pad: wp.int64,
                    out: wp.array2d(dtype=wp.int64)):
        """Row ``order[t]`` of ``out``: the nearest ``H`` grid points within ``radius`` of that query (``queries`` in
        world coordinates, the first ``count[0]`` real; ``order`` their own grid's cell order, so that neighbouring
        threads share cells) by grid row; without ``queries`` the grid's own points, thread ``t`` taking sorted point
        ``t``. Padding rows hold ``pad`` only."""
        t = wp.tid()
        H = out.shape[1]
        if queries.shape[0] == 0:
            row = int(grid.ids[t])
            real = t < grid.starts[grid.mask + 1]
            q = grid.points[t]
        else:
            row = int(order[t])
            q = wp.vec3(wp.vec3d(queries[row]) - origin[0])
            real = wp.int64(row) < count[0] and is_finite(q)
        d = Dists()
        ix = Ids()
        n = int(0)
        if real:
            lo2 = float(-1.0)
            hi = 0.5 * radius
            for _shell in range(2):  # the half ball, then (while the row is short) the shell out to the radius
                hi2 = hi * hi
                x0 = cell_coord(q[0] - hi, grid.inv_cell)
                x1 = cell_coord(q[0] + hi, grid.inv_cell)
                y0 = cell_coord(q[1] - hi, grid.inv_cell)
                y1 = cell_coord(q[1] + hi, grid.inv_cell)
                for z in range(cell_coord(q[2] - hi, grid.inv_cell), cell_coord(q[2] + hi, grid.inv_cell) + 1):
                    for y in range(y0, y1 + 1):
                        for x in range(x0, x1 + 1):
                            b = bucket_of(x, y, z, grid.mask)
                            for k in range(grid.starts[b], grid.starts[b + 1]):
                                p = grid.points[k]
                                d2 = wp.length_sq(p - q)
                                if d2 <= hi2 and d2 > lo2 and in_cell(p, x, y, z, grid.inv_cell):
                                    j = grid.ids[k]
                                    i = int(-1)  # the slot (d2, j) goes to, after the entries on its path move
                                    if n < H:  # sift up from the new leaf
                                        i = int(n)
                                        while i > 0 and before32(d[(i - 1) // 2], ix[(i - 1) // 2], d2, j):
                                            d[i] = d[(i - 1) // 2]
                                            ix[i] = ix[(i - 1) // 2]
                                            i = (i - 1) // 2
                                    elif before32(d2, j, d[0], ix[0]):  # replace the root, sift down
                                        i = int(0)
                                        c = int(1)
                                        while c < H:
                                            if c + 1 < H and before32(d[c], ix[c], d[c + 1], ix[c + 1]):
                                                c = c + 1
                                            if not before32(d2, j, d[c], ix[c]):
                                                break
                                            d[i] = d[c]
                                            ix[i] = ix[c]
                                            i = c
                                            c = 2 * c + 1
                                    if i >= 0:
                                        d[i] = d2
                                        ix[i] = j
                                    n += 1
                if n >= H:
                    break
                lo2 = hi2
                hi = radius
        m = wp.min(n, H)
        for h in range(H):  # the heap popped from its root: written in descending order from the row's end
            if h < m:
                e = m - 1 - h
                out[row, e] = wp.int64(ix[0])
                last = m - 1 - h  # the heap's last entry moves to the root and sifts down over the e entries left
                vd = d[last]
                vk = ix[last]
                i = int(0)
                c = int(1)
                while c < e:
                    if c + 1 < e and before32(d[c], ix[c], d[c + 1], ix[c + 1]):
                        c = c + 1
                    if not before32(vd, vk, d[c], ix[c]):
                        break
                    d[i] = d[c]
                    ix[i] = ix[c]
                    i = c
                    c = 2 * c + 1
                d[i] = vd
                ix[i] = vk
            else:
                out[row, h] = pad

    return radius_rows


ROW_CAPACITIES = (8, 64)  # heap sizes: the upsampling rows (1) and the pyramid's (32-39)
RADIUS_ROWS = {c: radius_rows_kernel(c) for c in ROW_CAPACITIES}

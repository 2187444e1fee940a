"""Hash-grid neighbour queries: the nearest ``H`` supports within a radius, sorted by distance.

``wp.HashGrid`` yields every point of the cells overlapping the query ball, in no order; these kernels
apply the radius test and keep the nearest ``H`` in a sorted row (ties broken by the lower index) by
insertion, in place in the output arrays; unused slots hold ``inf`` and the pad index. Grids are built
with cells of the query radius (see ``query_row``).
"""

import warp as wp


@wp.func
def insert_sorted(
    row: int,
    filled: int,
    d2: float,
    j: wp.int64,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
):
    """Insert ``(d2, j)`` into the first ``filled`` sorted entries of a row of capacity ``H``."""
    H = out_idx.shape[1]
    if filled == H:
        last_d = out_d2[row, H - 1]
        if d2 > last_d or (d2 == last_d and j > out_idx[row, H - 1]):
            return
    k = wp.min(filled, H - 1)
    while k > 0:
        prev_d = out_d2[row, k - 1]
        if prev_d < d2 or (prev_d == d2 and out_idx[row, k - 1] < j):
            break
        out_d2[row, k] = prev_d
        out_idx[row, k] = out_idx[row, k - 1]
        k -= 1
    out_d2[row, k] = d2
    out_idx[row, k] = j


@wp.func
def gather_shell(
    grid: wp.uint64,
    q: wp.vec3,
    row: int,
    inner2: float,
    outer: float,
    supports: wp.array(dtype=wp.vec3),
    support_offset: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
    n: int,
) -> int:
    """Insert the supports with ``inner2 < d² <= outer²``; returns the running count."""
    H = out_idx.shape[1]
    outer2 = outer * outer
    count = int(n)
    for j in wp.hash_grid_query(grid, q, outer):
        d2 = wp.length_sq(supports[support_offset + j] - q)
        if d2 <= outer2 and d2 > inner2:
            insert_sorted(row, wp.min(count, H), d2, wp.int64(support_offset + j), out_idx, out_d2)
            count += 1
    return count


@wp.func
def query_row(
    grid: wp.uint64,
    q: wp.vec3,
    row: int,
    radius: float,
    supports: wp.array(dtype=wp.vec3),
    support_offset: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
    counts: wp.array(dtype=wp.int64),
    pad: wp.int64,
    exact_counts: int,
):
    """Two shells on a grid of cell ``radius``: the inner ball ``d <= r/2`` visits at most 8 cells and,
    when it already holds ``H`` points (dense clouds), is the answer; otherwise the outer shell follows.
    ``counts[row]`` is exact with ``exact_counts``, else it is only known to be ``>= H`` after an early exit."""
    H = out_idx.shape[1]
    for h in range(H):
        out_idx[row, h] = pad
        out_d2[row, h] = wp.inf
    half = 0.5 * radius
    n = gather_shell(grid, q, row, -1.0, half, supports, support_offset, out_idx, out_d2, 0)
    if n < H or exact_counts != 0:
        n = gather_shell(grid, q, row, half * half, radius, supports, support_offset, out_idx, out_d2, n)
    counts[row] = wp.int64(n)


@wp.kernel
def radius_query(
    grid: wp.uint64,
    queries: wp.array(dtype=wp.vec3),
    query_offset: int,
    radius: float,
    supports: wp.array(dtype=wp.vec3),
    support_offset: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
    counts: wp.array(dtype=wp.int64),
    pad: wp.int64,
    exact_counts: int,
):
    """One thread per query row ``query_offset + tid``."""
    row = query_offset + wp.tid()
    query_row(grid, queries[row], row, radius, supports, support_offset, out_idx, out_d2, counts, pad, exact_counts)


@wp.kernel
def radius_query_self(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    offset: int,
    radius: float,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
    counts: wp.array(dtype=wp.int64),
    pad: wp.int64,
    exact_counts: int,
):
    """Queries are the supports: threads walk the grid's cell order, so neighbouring threads share cells."""
    local = wp.hash_grid_point_id(grid, wp.tid())
    row = offset + local
    query_row(grid, points[row], row, radius, points, offset, out_idx, out_d2, counts, pad, exact_counts)


@wp.kernel
def extend_rows(
    grid: wp.uint64,
    queries: wp.array(dtype=wp.vec3),
    rows: wp.array(dtype=wp.int64),
    inner: float,
    radius: float,
    supports: wp.array(dtype=wp.vec3),
    support_offset: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
    counts: wp.array(dtype=wp.int64),
):
    """Grow listed rows that hold every support within ``inner`` by the shell ``inner < d <= radius``
    (the retries of a growing-radius kNN)."""
    row = int(rows[wp.tid()])
    n = gather_shell(
        grid, queries[row], row, inner * inner, radius, supports, support_offset, out_idx, out_d2, int(counts[row])
    )
    counts[row] = wp.int64(n)

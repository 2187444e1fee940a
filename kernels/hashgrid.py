"""Hash-grid neighbour queries: the nearest ``H`` supports within a radius, sorted by distance.

``wp.HashGrid`` yields every point of the cells overlapping the query ball, in no order; these kernels
apply the radius test and keep the nearest ``H`` (ties broken by the lower index) in a max-heap held in
the output row itself, sorted ascending once at the end (by the kernel where ``Rows.sort`` is set, else by the op
afterwards); unused slots hold ``inf`` and the pad index. Grids are built
with cells of the query radius (see ``query_row``); a kNN search grows a short row's radius in the same thread, shell
by shell, on coarser grids built ahead (``Supports.levels``). Rows of at most ``max(LOCAL_CAPACITIES)`` keep their
heap in the thread instead (:func:`local_heap_kernels`).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


MAX_LEVELS = 8  # coarser grids a kNN search may build for its growing shells (see ``Supports``)
GrowthGrids = wp.types.vector(length=MAX_LEVELS, dtype=wp.uint64)
LevelCells = wp.types.vector(length=MAX_LEVELS, dtype=float)


@wp.struct
class Supports:
    """One cloud's supports: the hash grid over them, the points (every cloud of the batch) and the cloud's first
    row (``wp.hash_grid_query`` yields indices relative to it); for a kNN search, ``growth`` (0 for a radius search)
    coarser grids over the same points, ``levels[l]`` of cells ``level_cells[l]`` (ascending)."""

    grid: wp.uint64
    points: wp.array(dtype=wp.vec3)
    offset: int
    levels: GrowthGrids
    level_cells: LevelCells
    growth: int


@wp.func
def shell_grid(supports: Supports, radius: float) -> wp.uint64:
    """The grid a shell of outer radius ``radius`` scans: the coarsest whose cells are no larger (``supports.grid``
    when none is), so the shell covers few cells of few points."""
    grid = supports.grid
    for level in range(MAX_LEVELS):
        if level < supports.growth and supports.level_cells[level] <= radius:
            grid = supports.levels[level]
    return grid


@wp.func
def reach_of(q: wp.vec3, half_diagonal: float) -> float:
    """A radius past every support of a cloud from ``q`` (local frame: the origin is the support box's centre), with
    a margin over float32 rounding of the local coordinates and distances."""
    return (wp.length(q) + half_diagonal) * 1.0001 + 1.0e-6


@wp.struct
class Rows:
    """The neighbour table: ``idx [M, H]`` global support rows (``pad`` where unused), ``d2 [M, H]`` squared
    distances (``inf`` where unused), ``counts [M]`` supports found within the radius; ``sort`` (0/1) whether the
    kernels leave rows sorted ascending (else they stay max-heaps, sorted by the caller)."""

    idx: wp.array2d(dtype=wp.int64)
    d2: wp.array2d(dtype=float)
    counts: wp.array(dtype=wp.int64)
    pad: wp.int64
    sort: int


@wp.func
def before(da: float, ia: wp.int64, db: float, ib: wp.int64) -> bool:
    """The total order of neighbours: by distance, ties by lower index."""
    return da < db or (da == db and ia < ib)


@wp.func
def before32(da: float, ia: wp.int32, db: float, ib: wp.int32) -> bool:
    """:func:`before` of int32 rows (a thread-local heap's: rows are below 2³¹)."""
    return da < db or (da == db and ia < ib)


@wp.func
def swap(row: int, a: int, b: int, out_idx: wp.array2d(dtype=wp.int64), out_d2: wp.array2d(dtype=float)):
    d = out_d2[row, a]
    j = out_idx[row, a]
    out_d2[row, a] = out_d2[row, b]
    out_idx[row, a] = out_idx[row, b]
    out_d2[row, b] = d
    out_idx[row, b] = j


@wp.func
def sift_down(row: int, start: int, end: int, out_idx: wp.array2d(dtype=wp.int64), out_d2: wp.array2d(dtype=float)):
    """Restore the max-heap below ``start`` within the first ``end`` entries of a row."""
    i = int(start)
    while 2 * i + 1 < end:
        c = 2 * i + 1
        if c + 1 < end and before(out_d2[row, c], out_idx[row, c], out_d2[row, c + 1], out_idx[row, c + 1]):
            c = c + 1
        if not before(out_d2[row, i], out_idx[row, i], out_d2[row, c], out_idx[row, c]):
            break
        swap(row, i, c, out_idx, out_d2)
        i = c


@wp.func
def heap_push(
    row: int,
    filled: int,
    d2: float,
    j: wp.int64,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
):
    """Offer ``(d2, j)`` to a row kept as a max-heap of the nearest ``H`` seen (``filled`` entries so far)."""
    H = out_idx.shape[1]
    if filled < H:
        i = int(filled)
        while i > 0:
            parent = (i - 1) // 2
            if not before(out_d2[row, parent], out_idx[row, parent], d2, j):
                break
            out_d2[row, i] = out_d2[row, parent]
            out_idx[row, i] = out_idx[row, parent]
            i = parent
        out_d2[row, i] = d2
        out_idx[row, i] = j
    elif before(d2, j, out_d2[row, 0], out_idx[row, 0]):
        out_d2[row, 0] = d2
        out_idx[row, 0] = j
        sift_down(row, 0, H, out_idx, out_d2)


@wp.func
def heap_sort(row: int, m: int, out_idx: wp.array2d(dtype=wp.int64), out_d2: wp.array2d(dtype=float)):
    """Sort the first ``m`` entries of a max-heap row ascending (in place)."""
    end = int(m) - 1
    while end > 0:
        swap(row, 0, end, out_idx, out_d2)
        sift_down(row, 0, end, out_idx, out_d2)
        end -= 1


@wp.func
def gather_shell(q: wp.vec3, row: int, grid: wp.uint64, supports: Supports, inner2: float, outer: float, rows: Rows,
                 n: int) -> int:
    """Insert the supports with ``inner2 < d² <= outer²`` (found on ``grid``); returns the running count."""
    H = rows.idx.shape[1]
    outer2 = outer * outer
    count = int(n)
    for j in wp.hash_grid_query(grid, q, outer):
        d2 = wp.length_sq(supports.points[supports.offset + j] - q)
        if d2 <= outer2 and d2 > inner2:
            heap_push(row, wp.min(count, H), d2, wp.int64(supports.offset + j), rows.idx, rows.d2)
            count += 1
    return count


@wp.func
def query_row(q: wp.vec3, row: int, supports: Supports, radius: float, exact_counts: int, need: int,
              half_diagonal: float, rows: Rows):
    """The nearest ``H`` within ``radius`` on a grid of cell ``radius``. With ``exact_counts``, one pass over
    the ball (exact counts). Without, two shells: the inner ball ``d <= r/2`` (at most 8 cells) and, only
    when it holds fewer than ``H`` points, the outer shell — in dense clouds with ``H`` far below the count
    the inner ball is the answer, and ``counts[row]`` is then only known to be ``>= H``. A kNN search
    (``need > 0``) then adds the shells ``R < d <= 2R`` of doubling ``R`` (each on :func:`shell_grid`) while the row
    holds fewer than ``need`` and ``R`` is short of :func:`reach_of`: the row is then the exact ``need`` nearest."""
    H = rows.idx.shape[1]
    for h in range(H):
        rows.idx[row, h] = rows.pad
        rows.d2[row, h] = wp.inf
    if exact_counts != 0:
        n = gather_shell(q, row, supports.grid, supports, -1.0, radius, rows, 0)
    else:
        half = 0.5 * radius
        n = gather_shell(q, row, supports.grid, supports, -1.0, half, rows, 0)
        if n < H:
            n = gather_shell(q, row, supports.grid, supports, half * half, radius, rows, n)
    if need > 0:
        reach = reach_of(q, half_diagonal)
        outer = radius
        while n < need and outer <= reach:
            n = gather_shell(q, row, shell_grid(supports, 2.0 * outer), supports, outer * outer, 2.0 * outer, rows, n)
            outer = 2.0 * outer
    if rows.sort != 0:
        heap_sort(row, wp.min(n, H), rows.idx, rows.d2)
    rows.counts[row] = wp.int64(n)


@wp.kernel
def radius_query(
    queries: wp.array(dtype=wp.vec3), query_offset: int, supports: Supports, radius: float, exact_counts: int,
    need: int, half_diagonal: float, rows: Rows
):
    """One thread per query row ``query_offset + tid`` (:func:`query_row`)."""
    row = query_offset + wp.tid()
    query_row(queries[row], row, supports, radius, exact_counts, need, half_diagonal, rows)


@wp.kernel
def radius_query_self(supports: Supports, radius: float, exact_counts: int, need: int, half_diagonal: float,
                      rows: Rows):
    """Queries are the supports: threads walk the grid's cell order, so neighbouring threads share cells."""
    row = supports.offset + wp.hash_grid_point_id(supports.grid, wp.tid())
    query_row(supports.points[row], row, supports, radius, exact_counts, need, half_diagonal, rows)


LOCAL_CAPACITIES = (8, 16, 32, 64, 128)  # rows of at most this many neighbours keep their heap in the thread


def local_heap_kernels(capacity: int):
    """``(radius_query, radius_query_self)`` for rows of at most ``capacity`` neighbours: the same
    answers as the kernels above, from a max-heap held in thread-local vectors (on CUDA, local memory that a warp
    reads in whole lines, where a heap in the output rows costs a line per thread and step). Rows leave the
    thread sorted (an insertion sort of the heap, which is nearly in descending order) and are written once."""
    Dists = wp.types.vector(length=capacity, dtype=float)
    Ids = wp.types.vector(length=capacity, dtype=wp.int32)  # 8 bytes an entry with its distance

    @wp.func
    def fill_row(q: wp.vec3, row: int, supports: Supports, split: float, radius: float, need: int,
                 half_diagonal: float, rows: Rows):
        """Offer the supports with ``d <= split`` and, while the row holds fewer than ``H``, those with ``split < d
        <= radius`` to row ``row``; for a kNN search (``need > 0``) then the shells of doubling radius as
        :func:`query_row` does; write the row sorted and its count."""
        H = rows.idx.shape[1]
        d = Dists()
        ix = Ids()
        n = int(0)
        lo2 = float(-1.0)
        hi = split
        grid = supports.grid
        reach = reach_of(q, half_diagonal)
        while True:
            hi2 = hi * hi
            for j in wp.hash_grid_query(grid, q, hi):
                d2 = wp.length_sq(supports.points[supports.offset + j] - q)
                if d2 <= hi2 and d2 > lo2:
                    k = wp.int32(supports.offset + j)
                    i = int(-1)  # the slot (d2, k) goes to, after the entries on its path move
                    if n < H:  # sift up from the new leaf
                        i = int(n)
                        while i > 0 and before32(d[(i - 1) // 2], ix[(i - 1) // 2], d2, k):
                            d[i] = d[(i - 1) // 2]
                            ix[i] = ix[(i - 1) // 2]
                            i = (i - 1) // 2
                    elif before32(d2, k, d[0], ix[0]):  # replace the root, sift down
                        i = int(0)
                        c = int(1)
                        while c < H:
                            if c + 1 < H and before32(d[c], ix[c], d[c + 1], ix[c + 1]):
                                c = c + 1
                            if not before32(d2, k, d[c], ix[c]):
                                break
                            d[i] = d[c]
                            ix[i] = ix[c]
                            i = c
                            c = 2 * c + 1
                    if i >= 0:
                        d[i] = d2
                        ix[i] = k
                    n += 1
            if hi < radius:  # the outer shell of a radius search
                if n >= H:
                    break
                lo2 = hi2
                hi = radius
            elif n < need and hi <= reach:  # a kNN search's next shell, on a coarser grid
                lo2 = hi2
                hi = 2.0 * hi
                grid = shell_grid(supports, hi)
            else:
                break
        m = wp.min(n, H)
        for a in range(1, m):  # insertion sort, descending: a max-heap is nearly so already
            vd = d[a]
            vk = ix[a]
            b = a - 1
            while b >= 0 and before32(d[b], ix[b], vd, vk):
                d[b + 1] = d[b]
                ix[b + 1] = ix[b]
                b -= 1
            d[b + 1] = vd
            ix[b + 1] = vk
        for h in range(H):  # written ascending
            if h < m:
                rows.d2[row, h] = d[m - 1 - h]
                rows.idx[row, h] = wp.int64(ix[m - 1 - h])
            else:
                rows.d2[row, h] = wp.inf
                rows.idx[row, h] = rows.pad
        rows.counts[row] = wp.int64(n)

    @wp.func
    def first_split(radius: float, exact_counts: int) -> float:
        """Exact counts: one pass over the ball; else the half ball first (see :func:`query_row`)."""
        return wp.where(exact_counts != 0, radius, 0.5 * radius)

    @wp.kernel
    def local_radius_query(queries: wp.array(dtype=wp.vec3), query_offset: int, supports: Supports, radius: float,
                           exact_counts: int, need: int, half_diagonal: float, rows: Rows):
        row = query_offset + wp.tid()
        fill_row(queries[row], row, supports, first_split(radius, exact_counts), radius, need, half_diagonal, rows)

    @wp.kernel
    def local_radius_query_self(supports: Supports, radius: float, exact_counts: int, need: int,
                                half_diagonal: float, rows: Rows):
        row = supports.offset + wp.hash_grid_point_id(supports.grid, wp.tid())
        fill_row(supports.points[row], row, supports, first_split(radius, exact_counts), radius, need, half_diagonal,
                 rows)

    return local_radius_query, local_radius_query_self


LOCAL_KERNELS = {c: local_heap_kernels(c) for c in LOCAL_CAPACITIES}

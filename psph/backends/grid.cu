// Neighbour grid on the GPU: the CUDA version of the grid in psph/backends/cpu.py.
//
// Cells of size H / NSUB over the bounding box of all particles (owned and halos). A
// particle gets the key ix + nx (iy + ny iz); psph.backends.gpu sorts the particles by
// key (cupy.argsort, stable, so with NSUB = 1 the order is the numba backend's).
// Memory is O(N) however empty the bounding box is: only OCCUPIED cells have entries.
//   cell_keys     key of every particle (int32 keys when nx ny nz < 2^31, else int64)
//   mark_cells    flag[t] = 1 where sorted key t starts a new cell
//   (cupy.cumsum of flag gives the inclusive scan)
//   cell_table    scell[t] = occupied-cell number of sorted particle t;
//                 ukey[c], cstart[c] = key and first sorted index of occupied cell c
//   cell_ranges   for each occupied cell the NROWS = (2 NSUB + 1)^(d-1) rows of
//                 neighbour cells as sorted-index ranges (lo, hi), found by binary
//                 search in ukey: lo = searchsorted(skeys, first key, 'left'),
//                 hi = searchsorted(skeys, last key, 'right'), as the numba _ranges
//                 (one thread per cell and row).
// The x-cells ix-NSUB..ix+NSUB of a row are consecutive keys, so one range per row.
// Prefix (from psph.backends.gpu.build_sources): DIM, NSUB, NROWS.

typedef long long i64;

template <typename K>
__device__ __forceinline__ void cell_keys_impl(i64 n, const double* __restrict__ x,
                                               double xmin0, double xmin1, double xmin2,
                                               double inv_cell, i64 nc0, i64 nc1, i64 nc2,
                                               K* __restrict__ key)
{
    const i64 i = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (i >= n)
        return;
    // truncation toward zero as numba's np.int64(); x == xmax can round up to nc
    i64 k = 0;
    if (DIM > 2) {
        i64 cz = (i64)((x[i * DIM + (DIM > 2 ? 2 : 0)] - xmin2) * inv_cell);
        k = cz < nc2 - 1 ? cz : nc2 - 1;
    }
    if (DIM > 1) {
        i64 cy = (i64)((x[i * DIM + (DIM > 1 ? 1 : 0)] - xmin1) * inv_cell);
        k = k * nc1 + (cy < nc1 - 1 ? cy : nc1 - 1);
    }
    i64 cx = (i64)((x[i * DIM] - xmin0) * inv_cell);
    k = k * nc0 + (cx < nc0 - 1 ? cx : nc0 - 1);
    key[i] = (K)k;
}

extern "C" __global__ void cell_keys_i32(i64 n, const double* __restrict__ x, double xmin0,
                                         double xmin1, double xmin2, double inv_cell,
                                         i64 nc0, i64 nc1, i64 nc2, int* __restrict__ key)
{
    cell_keys_impl<int>(n, x, xmin0, xmin1, xmin2, inv_cell, nc0, nc1, nc2, key);
}

extern "C" __global__ void cell_keys_i64(i64 n, const double* __restrict__ x, double xmin0,
                                         double xmin1, double xmin2, double inv_cell,
                                         i64 nc0, i64 nc1, i64 nc2, i64* __restrict__ key)
{
    cell_keys_impl<i64>(n, x, xmin0, xmin1, xmin2, inv_cell, nc0, nc1, nc2, key);
}

template <typename K>
__device__ __forceinline__ void mark_cells_impl(i64 n, const K* __restrict__ skey,
                                                int* __restrict__ flag)
{
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    flag[t] = (t == 0 || skey[t] != skey[t - 1]) ? 1 : 0;
}

extern "C" __global__ void mark_cells_i32(i64 n, const int* skey, int* flag)
{
    mark_cells_impl<int>(n, skey, flag);
}

extern "C" __global__ void mark_cells_i64(i64 n, const i64* skey, int* flag)
{
    mark_cells_impl<i64>(n, skey, flag);
}

template <typename K>
__device__ __forceinline__ void cell_table_impl(i64 n, i64 ncap, const K* __restrict__ skey,
                                                const int* __restrict__ scan,
                                                int* __restrict__ scell, K* __restrict__ ukey,
                                                int* __restrict__ cstart)
{
    // ncap: rows of the cell tables, at least the occupied cells scan[n-1] when the
    // host read that count; otherwise a capacity from the last grid, ukey pre-filled
    // with a key above every cell's and cstart with n (the unused rows are empty
    // cells), and one spare row ncap whose range is empty. Where the count exceeds
    // ncap nothing is written past the tables and the particles of the cells beyond
    // go to the spare row (no neighbours: the wrong grid costs O(n), every later read
    // stays in bounds), and the driver redoes the evaluation (GPUBackend.tail_read).
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    const int c = scan[t] - 1;  // inclusive scan of the start flags
    scell[t] = c < ncap ? c : (int)ncap;
    if (c < ncap && (t == 0 || skey[t] != skey[t - 1])) {
        ukey[c] = skey[t];
        cstart[c] = (int)t;
    }
    if (t == n - 1 && c < ncap)
        cstart[c + 1] = (int)n;
}

extern "C" __global__ void cell_table_i32(i64 n, i64 ncap, const int* skey, const int* scan,
                                          int* scell, int* ukey, int* cstart)
{
    cell_table_impl<int>(n, ncap, skey, scan, scell, ukey, cstart);
}

extern "C" __global__ void cell_table_i64(i64 n, i64 ncap, const i64* skey, const int* scan,
                                          int* scell, i64* ukey, int* cstart)
{
    cell_table_impl<i64>(n, ncap, skey, scan, scell, ukey, cstart);
}

template <typename K>
__device__ __forceinline__ i64 lower_bound(const K* __restrict__ a, i64 n, i64 v)
{
    // first index with a[idx] >= v
    i64 lo = 0, hi = n;
    while (lo < hi) {
        const i64 mid = (lo + hi) >> 1;
        if ((i64)a[mid] < v)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

template <typename K>
__device__ __forceinline__ void cell_ranges_impl(i64 ncell, const K* __restrict__ ukey,
                                                 const int* __restrict__ cstart, i64 nc0,
                                                 i64 nc1, i64 nc2, int2* __restrict__ ranges)
{
    // One thread per (occupied cell, row): the row's range (lo, hi) of sorted indices.
    // lo: binary search for the row's first key; hi: the occupied cells from there on
    // whose key is <= the row's last key are at most 2 NSUB + 1, so a short scan finds
    // the end (the same index as upper_bound, with one binary search instead of two).
    const i64 tid = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (tid >= ncell * NROWS)
        return;
    const i64 c = tid / NROWS;
    const int r = (int)(tid - c * NROWS);
    i64 k = (i64)ukey[c];
    const i64 cx = k % nc0;
    k /= nc0;
    i64 cy = 0, cz = 0;
    if (DIM > 1) {
        cy = k % nc1;
        k /= nc1;
    }
    if (DIM > 2)
        cz = k;
    const i64 kx_lo = cx - NSUB > 0 ? cx - NSUB : 0;
    const i64 kx_hi = cx + NSUB < nc0 - 1 ? cx + NSUB : nc0 - 1;
    // rows in the numba order: dz outer, dy inner, each from -NSUB to NSUB
    const int dy = DIM > 1 ? r % (2 * NSUB + 1) : 0;
    const int dz = DIM > 2 ? r / (2 * NSUB + 1) : 0;
    int2 rr = make_int2(0, 0);
    i64 row = 0;
    bool ok = true;
    if (DIM > 2) {
        const i64 czz = cz + dz - NSUB;
        ok = ok && 0 <= czz && czz < nc2;
        row = czz;
    }
    if (DIM > 1) {
        const i64 cyy = cy + dy - NSUB;
        ok = ok && 0 <= cyy && cyy < nc1;
        row = row * nc1 + cyy;
    }
    if (ok) {
        const i64 base = row * nc0;
        i64 a = lower_bound<K>(ukey, ncell, base + kx_lo);
        rr.x = cstart[a];
        while (a < ncell && (i64)ukey[a] <= base + kx_hi)
            ++a;
        rr.y = cstart[a];
    }
    ranges[tid] = rr;
}

extern "C" __global__ void cell_ranges_i32(i64 ncell, const int* ukey, const int* cstart,
                                           i64 nc0, i64 nc1, i64 nc2, int2* ranges)
{
    cell_ranges_impl<int>(ncell, ukey, cstart, nc0, nc1, nc2, ranges);
}

extern "C" __global__ void cell_ranges_i64(i64 ncell, const i64* ukey, const int* cstart,
                                           i64 nc0, i64 nc1, i64 nc2, int2* ranges)
{
    cell_ranges_impl<i64>(ncell, ukey, cstart, nc0, nc1, nc2, ranges);
}

#define BBOX_THREADS 256

extern "C" __global__ void __launch_bounds__(BBOX_THREADS)
bbox_partial(i64 n, const double* __restrict__ x, double* __restrict__ out)
{
    // Bounding box, first pass: block b writes the min and max over its grid-stride
    // share of the particles to out[b][0][a], out[b][1][a]; the host reduces the blocks.
    // (cupy's min(axis=0) of an (n, 3) array runs one block per axis: far slower.)
    __shared__ double smin[DIM][BBOX_THREADS];
    __shared__ double smax[DIM][BBOX_THREADS];
    const double inf = __longlong_as_double(0x7ff0000000000000LL);
    double lo[DIM], hi[DIM];
    for (int a = 0; a < DIM; ++a) {
        lo[a] = inf;
        hi[a] = -inf;
    }
    for (i64 i = blockIdx.x * (i64)blockDim.x + threadIdx.x; i < n;
         i += (i64)gridDim.x * blockDim.x) {
        for (int a = 0; a < DIM; ++a) {
            const double v = x[i * DIM + a];
            lo[a] = fmin(lo[a], v);
            hi[a] = fmax(hi[a], v);
        }
    }
    for (int a = 0; a < DIM; ++a) {
        smin[a][threadIdx.x] = lo[a];
        smax[a][threadIdx.x] = hi[a];
    }
    __syncthreads();
    for (int s = BBOX_THREADS / 2; s > 0; s >>= 1) {
        if (threadIdx.x < s) {
            for (int a = 0; a < DIM; ++a) {
                smin[a][threadIdx.x] = fmin(smin[a][threadIdx.x], smin[a][threadIdx.x + s]);
                smax[a][threadIdx.x] = fmax(smax[a][threadIdx.x], smax[a][threadIdx.x + s]);
            }
        }
        __syncthreads();
    }
    if (threadIdx.x == 0) {
        for (int a = 0; a < DIM; ++a) {
            out[blockIdx.x * 2 * DIM + a] = smin[a][0];
            out[blockIdx.x * 2 * DIM + DIM + a] = smax[a][0];
        }
    }
}

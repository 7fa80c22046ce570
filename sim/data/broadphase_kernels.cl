// Broad-phase kernels of dve.sim (OpenCL C): uniform-grid hashing by sorted cell keys.
// Mirrors sim/broadphase.py operation for operation, so the pairs and their order are the
// numpy reference's: entries in body order, a bitonic sort on (key, body) (equal to numpy's
// stable sort, as one body never enters a cell twice), pairs per run in (first, second)
// order, compacted by prefix sums.
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

#define CELL_OFF (1L << 20)
#define CELL_MASK ((1L << 21) - 1)

inline long cell_key(long cx, long cy, long cz) {
    return ((cx + CELL_OFF) << 42) | ((cy + CELL_OFF) << 21) | (cz + CELL_OFF);
}

inline long key_coord(long key, int axis) {
    return ((key >> (42 - 21 * axis)) & CELL_MASK) - CELL_OFF;
}

// Cells per body: lowest cell and span per axis, and their product.
__kernel void cell_counts(__global const double *lo, __global const double *hi, double cell,
                          __global long *cmin, __global int *span, __global int *count,
                          int n) {
    int i = get_global_id(0);
    if (i >= n) return;
    int total = 1;
    for (int k = 0; k < 3; ++k) {
        long c0 = (long)floor(lo[3 * i + k] / cell);
        int s = (int)((long)floor(hi[3 * i + k] / cell) - c0 + 1);
        cmin[3 * i + k] = c0;
        span[3 * i + k] = s;
        total *= s;
    }
    count[i] = total;
}

// One entry (key, body) per cell a body overlaps, x fastest; the tail is padding that
// sorts last.
__kernel void cell_entries(__global const long *cmin, __global const int *span,
                           __global const int *start, __global const int *count,
                           __global long *key, __global int *body, int n, int entries,
                           int padded) {
    int i = get_global_id(0);
    if (i < n) {
        int sx = span[3 * i], sy = span[3 * i + 1], s0 = start[i];
        for (int k = 0; k < count[i]; ++k) {
            key[s0 + k] = cell_key(cmin[3 * i] + k % sx, cmin[3 * i + 1] + (k / sx) % sy,
                                   cmin[3 * i + 2] + k / (sx * sy));
            body[s0 + k] = i;
        }
    }
    for (int p = entries + i; p < padded; p += get_global_size(0)) {
        key[p] = LONG_MAX;
        body[p] = INT_MAX;
    }
}

// One compare-exchange stage of a bitonic sort on (key, body), ascending.
__kernel void bitonic_stage(__global long *key, __global int *body, int j, int k, int size) {
    int i = get_global_id(0), l = i ^ j;
    if (i >= size || l <= i) return;
    long ki = key[i], kl = key[l];
    int bi = body[i], bl = body[l];
    bool greater = ki > kl || (ki == kl && bi > bl);
    if (greater == ((i & k) == 0)) {
        key[i] = kl; key[l] = ki;
        body[i] = bl; body[l] = bi;
    }
}

// Pair test of broadphase.self_pairs: the boxes overlap and this cell holds the low
// corner of their intersection (so a pair sharing several cells is reported once).
inline bool keep_pair(__global const double *lo, __global const double *hi, int i, int j,
                      long key, double cell) {
    for (int k = 0; k < 3; ++k) {
        double li = lo[3 * i + k], lj = lo[3 * j + k];
        if (!(li <= hi[3 * j + k] && lj <= hi[3 * i + k])) return false;
        if ((long)floor(fmax(li, lj) / cell) != key_coord(key, k)) return false;
    }
    return true;
}

// Pass 1 counts, pass 2 writes: entry e pairs with every later entry of its run.
__kernel void run_pairs(__global const long *key, __global const int *body,
                        __global const double *lo, __global const double *hi, double cell,
                        __global int *count, __global const int *offset,
                        __global int *out_i, __global int *out_j, int entries, int write) {
    int e = get_global_id(0);
    if (e >= entries) return;
    long ke = key[e];
    int be = body[e], found = 0, o = write ? offset[e] : 0;
    for (int f = e + 1; f < entries && key[f] == ke; ++f) {
        if (!keep_pair(lo, hi, be, body[f], ke, cell)) continue;
        if (write) { out_i[o + found] = be; out_j[o + found] = body[f]; }
        ++found;
    }
    if (!write) count[e] = found;
}

// Work-group exclusive scan (Hillis-Steele in local memory); block totals go to sums.
__kernel void scan_block(__global int *data, __global int *sums, int n, __local int *tmp) {
    int g = get_global_id(0), l = get_local_id(0), size = get_local_size(0);
    int x = g < n ? data[g] : 0;
    tmp[l] = x;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int off = 1; off < size; off <<= 1) {
        int y = l >= off ? tmp[l - off] : 0;
        barrier(CLK_LOCAL_MEM_FENCE);
        tmp[l] += y;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (g < n) data[g] = tmp[l] - x;
    if (l == size - 1) sums[get_group_id(0)] = tmp[l];
}

__kernel void scan_add(__global int *data, __global const int *block_offset, int n) {
    int g = get_global_id(0);
    if (g < n) data[g] += block_offset[get_group_id(0)];
}

// Movers' entries (in body order, unsorted) against the sorted entries of the static grid
// (broadphase.StaticGrid.query): binary search for the first equal key, then the run.
__kernel void static_pairs(__global const long *key, __global const int *body,
                           __global const long *skey, __global const int *sbody, int sn,
                           __global const double *lo, __global const double *hi,
                           __global const double *slo, __global const double *shi,
                           double cell, __global int *count, __global const int *offset,
                           __global int *out_i, __global int *out_j, int entries,
                           int write) {
    int e = get_global_id(0);
    if (e >= entries) return;
    long ke = key[e];
    int be = body[e], first = 0, last = sn, found = 0, o = write ? offset[e] : 0;
    while (first < last) {
        int mid = first + (last - first) / 2;
        if (skey[mid] < ke) first = mid + 1; else last = mid;
    }
    for (int f = first; f < sn && skey[f] == ke; ++f) {
        int s = sbody[f];
        bool keep = true;
        for (int k = 0; k < 3 && keep; ++k) {
            double li = lo[3 * be + k], ls = slo[3 * s + k];
            keep = li <= shi[3 * s + k] && ls <= hi[3 * be + k]
                   && (long)floor(fmax(li, ls) / cell) == key_coord(ke, k);
        }
        if (!keep) continue;
        if (write) { out_i[o + found] = be; out_j[o + found] = s; }
        ++found;
    }
    if (!write) count[e] = found;
}

// Box contact kernels of dve.sim (OpenCL C): sphere-box and box-box (separating axes).
// Each mirrors its numpy reference in sim/narrow_round.py and sim/narrow_box.py step by
// step (same axes, tie-breaks, hysteresis, clipping order, manifold reduction and feature
// codes) so results agree to round-off. Rotation matrices are row-major 3x3 with the body
// axes as columns; one work item per pair writes fixed-size candidate slots that the host
// flattens like contacts.from_candidates.
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

#define SLOTS 8

inline double3 ld3(__global const double *p, int i) { return vload3(i, p); }
inline void st3(__global double *p, int i, double3 x) { vstore3(x, i, p); }

typedef struct { double3 c[3]; } Frame;  // body axes (matrix columns)

inline Frame load_frame(__global const double *rot, int i) {
    __global const double *r = rot + 9 * i;
    Frame f;
    for (int k = 0; k < 3; ++k) f.c[k] = (double3)(r[k], r[3 + k], r[6 + k]);
    return f;
}

// Explicit products in numpy's order (the built-ins may fuse or reorder them), so
// near-ties in the manifold reduction break the same way as in the reference.
inline double dot3(double3 a, double3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline double3 cross3(double3 a, double3 b) {
    return (double3)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}
inline double norm3(double3 a) { return sqrt(dot3(a, a)); }

inline double comp(double3 v, int k) { return k == 0 ? v.x : (k == 1 ? v.y : v.z); }
inline double sgn(double x) { return x > 0.0 ? 1.0 : (x < 0.0 ? -1.0 : 0.0); }
inline double3 to_local(Frame f, double3 d) {
    return (double3)(dot3(f.c[0], d), dot3(f.c[1], d), dot3(f.c[2], d));
}
inline double3 to_world(Frame f, double3 l) { return f.c[0] * l.x + f.c[1] * l.y + f.c[2] * l.z; }

// Sphere rows a against box rows b: narrow_round.round_vs_convex with box_closest.
__kernel void sphere_box(__global const int *a, __global const int *b,
                         __global const double *pos, __global const double *rot,
                         __global const double *dims, __global const double *margin,
                         __global double *depth, __global double *normal,
                         __global double *point, __global char *valid, int m) {
    int c = get_global_id(0);
    if (c >= m) return;
    int ia = a[c], ib = b[c];
    double3 x = ld3(pos, ia), h = ld3(dims, ib);
    double r = dims[3 * ia];
    Frame f = load_frame(rot, ib);
    double3 q_local = to_local(f, x - ld3(pos, ib));
    double3 diff = q_local - clamp(q_local, -h, h);
    double out_dist = norm3(diff);
    double3 gap = h - fabs(q_local);
    int ax = 0;
    for (int k = 1; k < 3; ++k) if (comp(gap, k) < comp(gap, ax)) ax = k;
    double3 n_local, n_in;
    double side = comp(q_local, ax) >= 0.0 ? 1.0 : -1.0;
    n_in = ax == 0 ? (double3)(side, 0.0, 0.0)
                   : (ax == 1 ? (double3)(0.0, side, 0.0) : (double3)(0.0, 0.0, side));
    bool outside = out_dist > 1e-12;
    n_local = outside ? diff / out_dist : n_in;
    double dist = outside ? out_dist : -comp(gap, ax);
    double3 n_out = to_world(f, n_local);
    double dp = r - dist;
    depth[c] = dp;
    st3(normal, c, -n_out);
    st3(point, c, x - n_out * (0.5 * (r + dist)));
    valid[c] = dp > -margin[c];
}

// ---- box-box -------------------------------------------------------------------------

// geometry.closest_segment_segment (Ericson 5.1.9).
inline double2 closest_segments(double3 p1, double3 q1, double3 p2, double3 q2) {
    double3 d1 = q1 - p1, d2 = q2 - p2, r = p1 - p2;
    double a = dot3(d1, d1), e = dot3(d2, d2), f = dot3(d2, r), c = dot3(d1, r), b = dot3(d1, d2);
    double eps = 1e-12, denom = a * e - b * b;
    double s = denom > eps ? clamp((b * f - c * e) / denom, 0.0, 1.0) : 0.0;
    if (a <= eps) s = 0.0;
    double t = e > eps ? (b * s + f) / e : 0.0;
    double tc = clamp(t, 0.0, 1.0);
    if (t != tc && a > eps) s = clamp((tc * b - c) / a, 0.0, 1.0);
    return (double2)(s, tc);
}

// geometry.clip_polygon against the four side planes of the reference face.
inline void clip_face(double3 *poly, int *code, int *count, double3 *pn, double *pd) {
    for (int p = 0; p < 4; ++p) {
        int cnt = *count, k = 0;
        double3 np_[SLOTS];
        int nc[SLOTS];
        for (int idx = 0; idx < cnt && k < SLOTS; ++idx) {
            int nxt = idx + 1 < cnt ? idx + 1 : 0;
            double dist = dot3(poly[idx], pn[p]) - pd[p];
            double dnext = dot3(poly[nxt], pn[p]) - pd[p];
            bool in = dist <= 0.0, in_next = dnext <= 0.0;
            if (in) { np_[k] = poly[idx]; nc[k] = code[idx]; ++k; }
            if (in != in_next && k < SLOTS) {
                double t = dist / (dist - dnext);
                np_[k] = poly[idx] + (poly[nxt] - poly[idx]) * t;
                nc[k] = (code[idx] * 131 + code[nxt] * 17 + 7 * (p + 1)) % 4093;
                ++k;
            }
        }
        for (int q = 0; q < k; ++q) { poly[q] = np_[q]; code[q] = nc[q]; }
        *count = k;
    }
}

// contacts.reduce_manifold: at most four points spanning the largest area.
inline void reduce_four(double3 *pts, double *depth, bool *ok, double3 n) {
    int valid = 0, i0 = -1, i1 = -1, i2 = -1, i3 = -1;
    for (int k = 0; k < SLOTS; ++k) valid += ok[k];
    if (valid <= 4) return;
    for (int k = 0; k < SLOTS; ++k) if (ok[k] && (i0 < 0 || depth[k] > depth[i0])) i0 = k;
    double best = 0.0;
    for (int k = 0; k < SLOTS; ++k) {
        double3 d = pts[k] - pts[i0];
        double d2 = dot3(d, d);
        if (ok[k] && (i1 < 0 || d2 > best)) { i1 = k; best = d2; }
    }
    double3 e = pts[i1] - pts[i0];
    double hi = 0.0, lo = 0.0;
    for (int k = 0; k < SLOTS; ++k) {
        if (!ok[k]) continue;
        double area = dot3(cross3(e, pts[k] - pts[i0]), n);
        if (i2 < 0 || area > hi) { i2 = k; hi = area; }
        if (i3 < 0 || area < lo) { i3 = k; lo = area; }
    }
    for (int k = 0; k < SLOTS; ++k) ok[k] = ok[k] && (k == i0 || k == i1 || k == i2 || k == i3);
}

// Oriented box pairs: narrow_box.box_box. kind 0: separated, 1: face manifold (up to 4
// of the SAT slots valid), 2: edge-edge (slot 0).
__kernel void box_box(__global const int *a, __global const int *b,
                      __global const double *pos, __global const double *rot,
                      __global const double *dims, __global const double *margin,
                      __global char *kind, __global double *normal,
                      __global double *point, __global double *depth,
                      __global char *valid, __global long *feature, int m) {
    int c = get_global_id(0);
    if (c >= m) return;
    int ia = a[c], ib = b[c];
    double3 pa = ld3(pos, ia), pb = ld3(pos, ib), ha = ld3(dims, ia), hb = ld3(dims, ib);
    Frame ra = load_frame(rot, ia), rb = load_frame(rot, ib);
    double3 t = pb - pa;
    double3 axes[15];
    double overlap[15], dist[15], lowest = INFINITY;
    for (int k = 0; k < 3; ++k) { axes[k] = ra.c[k]; axes[3 + k] = rb.c[k]; }
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) axes[6 + 3 * i + j] = cross3(ra.c[i], rb.c[j]);
    for (int k = 0; k < 15; ++k) {
        double len = norm3(axes[k]);
        bool ok = len > 1e-6;
        if (ok) axes[k] = axes[k] / len;
        double proj_a = 0.0, proj_b = 0.0;
        for (int i = 0; i < 3; ++i) {
            proj_a += fabs(dot3(axes[k], ra.c[i])) * comp(ha, i);
            proj_b += fabs(dot3(axes[k], rb.c[i])) * comp(hb, i);
        }
        dist[k] = dot3(axes[k], t);
        overlap[k] = ok ? proj_a + proj_b - fabs(dist[k]) : INFINITY;
        lowest = fmin(lowest, overlap[k]);
    }
    for (int s = 0; s < SLOTS; ++s) valid[SLOTS * c + s] = 0;
    kind[c] = 0;
    if (!(lowest > -margin[c])) return;
    int fa = 0, fb = 3, fe = 6;
    for (int k = 1; k < 3; ++k) if (overlap[k] < overlap[fa]) fa = k;
    for (int k = 4; k < 6; ++k) if (overlap[k] < overlap[fb]) fb = k;
    for (int k = 7; k < 15; ++k) if (overlap[k] < overlap[fe]) fe = k;
    double o_fa = overlap[fa], o_fb = overlap[fb], o_e = overlap[fe];
    bool use_b = o_fb + 5e-4 + 0.02 * fabs(o_fa) < o_fa;
    int face = use_b ? fb : fa;
    double o_face = use_b ? o_fb : o_fa;
    bool use_edge = o_e + 1e-3 + 0.05 * fabs(o_face) < o_face;
    int best = use_edge ? fe : face;
    double3 n = axes[best] * (dist[best] >= 0.0 ? 1.0 : -1.0);
    st3(normal, c, n);

    if (use_edge) {
        int i = (best - 6) / 3, j = (best - 6) % 3;
        double3 sa, sb;
        double wa[3], wb[3];
        for (int k = 0; k < 3; ++k) {
            wa[k] = k == i ? 0.0 : sgn(dot3(ra.c[k], n)) * comp(ha, k);
            wb[k] = k == j ? 0.0 : -sgn(dot3(rb.c[k], n)) * comp(hb, k);
        }
        sa = (double3)(wa[0], wa[1], wa[2]);
        sb = (double3)(wb[0], wb[1], wb[2]);
        double3 ea = pa + to_world(ra, sa), eb = pb + to_world(rb, sb);
        double3 da = ra.c[i] * comp(ha, i), db = rb.c[j] * comp(hb, j);
        double2 st = closest_segments(ea - da, ea + da, eb - db, eb + db);
        double3 ca = ea - da + 2.0 * da * st.x, cb = eb - db + 2.0 * db * st.y;
        kind[c] = 2;
        st3(point, SLOTS * c, 0.5 * (ca + cb));
        depth[SLOTS * c] = overlap[best];
        valid[SLOTS * c] = 1;
        feature[SLOTS * c] = best;
        return;
    }
    // Face manifold: the incident face of the other box clipped by the reference face.
    bool ref_is_a = best < 3;
    double3 ref_pos = ref_is_a ? pa : pb, inc_pos = ref_is_a ? pb : pa;
    Frame ref = ref_is_a ? ra : rb, inc = ref_is_a ? rb : ra;
    double3 ref_half = ref_is_a ? ha : hb, inc_half = ref_is_a ? hb : ha;
    double3 ref_n = ref_is_a ? n : -n;
    int ref_axis = best % 3;
    int j = 0;
    double align[3];
    for (int k = 0; k < 3; ++k) align[k] = dot3(inc.c[k], ref_n);
    for (int k = 1; k < 3; ++k) if (fabs(align[k]) > fabs(align[j])) j = k;
    double sign = -sgn(align[j]);
    if (sign == 0.0) sign = 1.0;
    double3 center = inc_pos + (inc.c[j] * sign) * comp(inc_half, j);
    int j1 = (j + 1) % 3, j2 = (j + 2) % 3;
    double3 s1 = inc.c[j1] * comp(inc_half, j1), s2 = inc.c[j2] * comp(inc_half, j2);
    double3 poly[SLOTS];
    int code[SLOTS], count = 4;
    const double quad[4][2] = {{1, 1}, {-1, 1}, {-1, -1}, {1, -1}};
    for (int q = 0; q < 4; ++q) {
        poly[q] = center + quad[q][0] * s1 + quad[q][1] * s2;
        code[q] = q;
    }
    int inc_code = j * 2 + (sign > 0.0);
    int i1 = (ref_axis + 1) % 3, i2 = (ref_axis + 2) % 3;
    double3 u = ref.c[i1], v = ref.c[i2];
    double hu = comp(ref_half, i1), hv = comp(ref_half, i2);
    double cu = dot3(u, ref_pos), cv = dot3(v, ref_pos), slack = 1e-3 * fmax(hu, hv);
    double3 pn[4] = {u, -u, v, -v};
    double pd[4] = {cu + hu + slack, -cu + hu + slack, cv + hv + slack, -cv + hv + slack};
    clip_face(poly, code, &count, pn, pd);
    double face_offset = dot3(ref_n, ref_pos) + comp(ref_half, ref_axis);
    double dp[SLOTS];
    bool ok[SLOTS];
    for (int k = 0; k < SLOTS; ++k) {
        dp[k] = k < count ? face_offset - dot3(poly[k], ref_n) : 0.0;
        ok[k] = k < count && dp[k] > -margin[c];
    }
    reduce_four(poly, dp, ok, n);
    long base = (long)(best * 6 + inc_code) + 64;
    kind[c] = 1;
    for (int k = 0; k < count; ++k) {
        st3(point, SLOTS * c + k, poly[k] + ref_n * (0.5 * dp[k]));
        depth[SLOTS * c + k] = dp[k];
        valid[SLOTS * c + k] = ok[k];
        feature[SLOTS * c + k] = base * 4096 + code[k];
    }
}

// Boxes a against planes b (normal = the plane's local +z): narrow_box.box_plane, the
// corners within the margin, at most four kept.
__kernel void box_plane(__global const int *a, __global const int *b,
                        __global const double *pos, __global const double *rot,
                        __global const double *dims, __global const double *margin,
                        __global double *normal, __global double *point,
                        __global double *depth, __global char *valid, int m) {
    int c = get_global_id(0);
    if (c >= m) return;
    int ia = a[c], ib = b[c];
    double3 pa = ld3(pos, ia), h = ld3(dims, ia), plane_p = ld3(pos, ib);
    Frame f = load_frame(rot, ia);
    double3 plane_n = load_frame(rot, ib).c[2];
    double3 corner[SLOTS];
    double dp[SLOTS];
    bool ok[SLOTS];
    for (int k = 0; k < SLOTS; ++k) {
        double3 s = (double3)(k & 4 ? 1.0 : -1.0, k & 2 ? 1.0 : -1.0, k & 1 ? 1.0 : -1.0);
        corner[k] = pa + to_world(f, s * h);
        dp[k] = -dot3(corner[k] - plane_p, plane_n);
        ok[k] = dp[k] > -margin[c];
    }
    reduce_four(corner, dp, ok, -plane_n);
    st3(normal, c, -plane_n);
    for (int k = 0; k < SLOTS; ++k) {
        st3(point, SLOTS * c + k, corner[k] + plane_n * (0.5 * dp[k]));
        depth[SLOTS * c + k] = dp[k];
        valid[SLOTS * c + k] = ok[k];
    }
}

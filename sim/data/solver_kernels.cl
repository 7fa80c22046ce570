// Contact solver kernels of dve.sim (OpenCL C, double precision).
// Layout: bodies have v, w as n x 3; contacts keep Jacobian rows as m x 3 x 3
// (contact, direction [normal, tangent1, tangent2], xyz). A colour batch never holds two
// contacts of one moving body, so a work item may update its bodies without atomics.
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

inline double3 ld3(__global const double *p, int i) { return vload3(i, p); }
inline void st3(__global double *p, int i, double3 x) { vstore3(x, i, p); }

__kernel void add_gravity(__global double *v, __global const double *gdv, int n3) {
    int i = get_global_id(0);
    if (i < n3) v[i] += gdv[i];
}

__kernel void advance(__global double *disp, __global double *turn, __global const double *v,
                      __global const double *w, double h, int n3) {
    int i = get_global_id(0);
    if (i < n3) { disp[i] += v[i] * h; turn[i] += w[i] * h; }
}

__kernel void targets(__global double *goal, __global double *total, __global const double *lam,
                      __global const int *a, __global const int *b,
                      __global const double *ra, __global const double *rb,
                      __global const double *jd, __global const double *depth0,
                      __global const double *disp, __global const double *turn,
                      double h, double baumgarte, double slop, double max_push, int m,
                      int first) {
    int c = get_global_id(0);
    if (c >= m) return;
    if (!first) total[c] += lam[3 * c];
    int ia = a[c], ib = b[c];
    double3 n = ld3(jd, 3 * c);
    double3 mb = ld3(disp, ib) + cross(ld3(turn, ib), ld3(rb, c));
    double3 ma = ld3(disp, ia) + cross(ld3(turn, ia), ld3(ra, c));
    double d = depth0[c] - dot(mb - ma, n);
    double push = fmin(baumgarte * fmax(d - slop, 0.0) / h, max_push);
    goal[c] = d < 0.0 ? d / h : push;
}

inline void push_bodies(int c, int ia, int ib, double3 dl, __global double *v, __global double *w,
                        __global const double *inv_mass, __global const double *jd,
                        __global const double *jia, __global const double *jib) {
    double3 p = dl.x * ld3(jd, 3 * c) + dl.y * ld3(jd, 3 * c + 1) + dl.z * ld3(jd, 3 * c + 2);
    double3 dwa = dl.x * ld3(jia, 3 * c) + dl.y * ld3(jia, 3 * c + 1) + dl.z * ld3(jia, 3 * c + 2);
    double3 dwb = dl.x * ld3(jib, 3 * c) + dl.y * ld3(jib, 3 * c + 1) + dl.z * ld3(jib, 3 * c + 2);
    if (inv_mass[ia] > 0.0) { st3(v, ia, ld3(v, ia) - p * inv_mass[ia]); st3(w, ia, ld3(w, ia) - dwa); }
    if (inv_mass[ib] > 0.0) { st3(v, ib, ld3(v, ib) + p * inv_mass[ib]); st3(w, ib, ld3(w, ib) + dwb); }
}

__kernel void warm_apply(__global const int *idx, int count, __global const int *a,
                         __global const int *b, __global double *v, __global double *w,
                         __global const double *inv_mass, __global const double *lam,
                         __global const double *jd, __global const double *jia,
                         __global const double *jib) {
    int g = get_global_id(0);
    if (g >= count) return;
    int c = idx[g];
    push_bodies(c, a[c], b[c], ld3(lam, c), v, w, inv_mass, jd, jia, jib);
}

__kernel void sweep(__global const int *idx, int count, __global const int *a,
                    __global const int *b, __global double *v, __global double *w,
                    __global const double *inv_mass, __global double *lam,
                    __global const double *goal, __global const double *mu,
                    __global const double *jd, __global const double *jca,
                    __global const double *jcb, __global const double *jia,
                    __global const double *jib, __global const double *jk) {
    int g = get_global_id(0);
    if (g >= count) return;
    int c = idx[g], ia = a[c], ib = b[c];
    double3 dv = ld3(v, ib) - ld3(v, ia), wa = ld3(w, ia), wb = ld3(w, ib);
    double s[3];
    for (int k = 0; k < 3; ++k)
        s[k] = dot(ld3(jd, 3 * c + k), dv) + dot(ld3(jcb, 3 * c + k), wb)
             - dot(ld3(jca, 3 * c + k), wa);
    double3 old = ld3(lam, c);
    double ln = fmax(old.x - (s[0] - goal[c]) * jk[3 * c], 0.0);
    double l1 = old.y - s[1] * jk[3 * c + 1];
    double l2 = old.z - s[2] * jk[3 * c + 2];
    double limit = mu[c] * ln, mag = hypot(l1, l2);
    double scale = mag > limit ? limit / (mag > 0.0 ? mag : 1.0) : 1.0;
    double3 nw = (double3)(ln, l1 * scale, l2 * scale);
    st3(lam, c, nw);
    push_bodies(c, ia, ib, nw - old, v, w, inv_mass, jd, jia, jib);
}

// Sphere-sphere contacts for broad-phase pairs: depth, normal (a to b), midpoint.
__kernel void sphere_pairs(__global const int *a, __global const int *b,
                           __global const double *pos, __global const double *radius,
                           __global double *depth, __global double *normal,
                           __global double *point, int m) {
    int c = get_global_id(0);
    if (c >= m) return;
    double3 pa = ld3(pos, a[c]), d = ld3(pos, b[c]) - pa;
    double len = length(d);
    double3 n = len > 1e-12 ? d / len : (double3)(0.0, 0.0, 1.0);
    double ra = radius[a[c]], dp = ra + radius[b[c]] - len;
    depth[c] = dp;
    st3(normal, c, n);
    st3(point, c, pa + n * (ra - 0.5 * dp));
}

// Semi-implicit Euler position update with the exact rotation of a constant spin.
__kernel void integrate(__global double *pos, __global double *quat,
                        __global const double *disp, __global const double *turn,
                        __global const int *rows, int count) {
    int g = get_global_id(0);
    if (g >= count) return;
    int i = rows[g];
    st3(pos, i, ld3(pos, i) + ld3(disp, i));
    double3 r = ld3(turn, i);
    double angle = length(r);
    double s = angle > 1e-12 ? sin(0.5 * angle) / angle : 0.5;
    double4 dq = (double4)(r * s, cos(0.5 * angle));
    double4 q = vload4(i, quat);
    double4 o = (double4)(dq.w * q.x + dq.x * q.w + dq.y * q.z - dq.z * q.y,
                          dq.w * q.y - dq.x * q.z + dq.y * q.w + dq.z * q.x,
                          dq.w * q.z + dq.x * q.y - dq.y * q.x + dq.z * q.w,
                          dq.w * q.w - dq.x * q.x - dq.y * q.y - dq.z * q.z);
    vstore4(o / length(o), i, quat);
}

// Density summation, equation of state and neighbour count: the CUDA versions of
// psph.schemes.common.density, CPUBackend.eos and psph.backends.cpu._count_neighbours.
// Compile-time constants and the neighbour layout: see common.cuh.
#include "common.cuh"

extern "C" __global__ void density(i64 n, i64 n_owned, const i64* __restrict__ order,
                                   const unsigned char* __restrict__ kind,
                                   const Vec4* __restrict__ P, const int* __restrict__ scell,
                                   const int2* __restrict__ ranges, real H, real norm,
                                   double* __restrict__ rho)
{
    // rho_a = sum_b m_b W_ab over all neighbours, self term included, for owned FLUID
    // particles; FROZEN particles keep their rho. ``norm`` = sigma / H^d.
    // No early return: every lane of a warp takes part in the neighbour walk.
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    const i64 i = t < n ? order[t] : n_owned;
    const bool active = i < n_owned && kind[i] != FROZEN;
    const real H2 = H * H;
    const real inv_H = R(1.0) / H;
    const Vec4 a = active ? P[t] : Vec4{};
    const int2* rr = ranges + (active ? (i64)scell[t] * NROWS : 0);
    real s = R(0.0);
    for_each_neighbour<true>(active, t, a, P, rr, H2,
        [&](int, const Vec4& b, real, real, real, real r2) {
            s += b.w * kernel_w(psqrt(r2) * inv_H);
        });
    if (active)
        rho[i] = (double)(s * norm);
}

extern "C" __global__ void eos(i64 n_owned, const unsigned char* __restrict__ kind,
                               const double* __restrict__ rho, const double* __restrict__ e,
                               double gamma, double* __restrict__ p, double* __restrict__ c)
{
    // ideal gas p = (gamma - 1) rho e, c = sqrt(gamma p / rho), owned FLUID particles;
    // always float64, on the ParticleSet's own arrays
    const i64 i = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (i >= n_owned || kind[i] != 0)
        return;
    const double pi = (gamma - 1.0) * rho[i] * e[i];
    p[i] = pi;
    c[i] = sqrt(gamma * pi / rho[i]);
}

extern "C" __global__ void count_neighbours(i64 n, i64 n_owned, const i64* __restrict__ order,
                                            const Vec4* __restrict__ P,
                                            const int* __restrict__ scell,
                                            const int2* __restrict__ ranges, real H,
                                            int* __restrict__ nb, int* __restrict__ cand)
{
    // Diagnostic: neighbours (r < H, self excluded) and candidates (entries of the key
    // ranges, self included) of each owned particle, in ParticleSet order.
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    const i64 i = order[t];
    if (i >= n_owned)
        return;
    const real H2 = H * H;
    const Vec4 a = P[t];
    const int2* rr = ranges + (i64)scell[t] * NROWS;
    int cnt = 0, all = 0;
    for (int k = 0; k < NROWS; ++k) {
        const int2 r = rr[k];
        all += r.y - r.x;
        for (int j = r.x; j < r.y; ++j) {
            const Vec4 b = P[j];
            real d = a.x - b.x;
            real r2 = d * d;
            if (DIM > 1) {
                d = a.y - b.y;
                r2 += d * d;
            }
            if (DIM > 2) {
                d = a.z - b.z;
                r2 += d * d;
            }
            if (r2 < H2)
                ++cnt;
        }
    }
    nb[i] = cnt - 1;
    cand[i] = all;
}

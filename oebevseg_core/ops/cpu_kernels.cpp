// CPU kernels for EBC: Mamba's selective scan, fused (one pass over the sequence per block
// of 16 channels, the state (n x 16) kept in cache, every per-step quantity computed in
// registers), and the causal depthwise conv1d + SiLU in front of it.
//
//   dt_t = softplus(delta_t + bias)   (softplus and bias optional)
//   h_t  = exp(dt_t A) h_{t-1} + dt_t u_t B_t      y_t = C_t . h_t + D u_t     (per channel)
//
// Layouts (float32): u, delta, y, g, du, ddelta (b, l, d) and B, C, dB, dC (b, l, n) with
// any strides (token-major, or transposed views of mamba_ssm's (b, d, l) and (b, n, l));
// contiguous A, dA (b, n, d), bias, D, dbias, dD (b, d) or null, and ckpt
// (b, ceil(l / T), n, d), the state before step c * T, from which the backward recomputes
// each chunk. Autocast and the z gate stay in PyTorch (oebevseg_core/ops/fused_scan.py).
//
// Built by oebevseg_core/ops/cpu_kernels.py with the compiler at hand into a plain shared
// library (no Python or torch headers) and called through ctypes, which releases the GIL.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include <omp.h>

namespace {

constexpr int W = 16;  // channels per block
// W floats as one value: the compiler maps it to one AVX-512 register, two AVX2 ones, or
// whatever the CPU has (GCC/Clang vector extensions).
typedef float vf __attribute__((vector_size(W * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(W * sizeof(int32_t))));

// exp on every lane: Cephes' expf (round to nearest by ln 2, degree-6 polynomial), without
// branches or libm calls. Relative error about 2e-7; 0 below about -87.3 (where the true
// value leaves float's normal range).
inline vf vexp(vf v) {
    const vf lo = vf{} - 100.0f, hi = vf{} + 88.0f;
    v = v < lo ? lo : v;
    v = v > hi ? hi : v;
    const vf magic = vf{} + 12582912.0f;  // 1.5 * 2^23: adding it rounds to an integer
    const vf k = (v * 1.44269504088896341f + magic) - magic;
    const vf r = v - k * 0.693359375f + k * 2.12194440e-4f;
    vf p = vf{} + 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    vi e = __builtin_convertvector(k, vi) + 127;  // the biased exponent of 2^k
    e = e < 0 ? vi{} : e;                         // 2^k = 0 below the normal range
    vf s;
    e <<= 23;
    std::memcpy(&s, &e, sizeof s);
    return p * s;
}

// log(1 + y) for y in [0, 1] (Cephes' logf polynomial on the mantissa, the argument kept
// as y itself below sqrt(2) - 1, so small y lose nothing to the rounding of 1 + y).
inline vf vlog1p01(vf y) {
    const auto big = y > 0.41421356237f;
    const vf f = big ? (y - 1.0f) * 0.5f : y;
    const vf e = big ? vf{} + 1.0f : vf{};
    const vf z = f * f;
    vf p = vf{} + 7.0376836292e-2f;
    p = p * f - 1.1514610310e-1f;
    p = p * f + 1.1676998740e-1f;
    p = p * f - 1.2420140846e-1f;
    p = p * f + 1.4249322787e-1f;
    p = p * f - 1.6668057665e-1f;
    p = p * f + 2.0000714765e-1f;
    p = p * f - 2.4999993993e-1f;
    p = p * f + 3.3333331174e-1f;
    return f + (p * f * z - 0.5f * z) + e * 0.69314718056f;
}

inline vf vabs(vf x) { return x < 0.0f ? -x : x; }

// softplus(x) = max(x, 0) + log(1 + exp(-|x|)), and its derivative sigmoid(x).
inline vf vsoftplus(vf x) { return (x > 0.0f ? x : vf{}) + vlog1p01(vexp(-vabs(x))); }
inline vf vsigmoid(vf x) { return 1.0f / (1.0f + vexp(-x)); }

// The sum of the lanes, as a tree of rotations (a plain loop would add them one by one: float
// addition is not associative, so the compiler keeps the order).
inline float hsum(vf v) {
    v += __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7);
    v += __builtin_shufflevector(v, v, 4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11);
    v += __builtin_shufflevector(v, v, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    v += __builtin_shufflevector(v, v, 1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14);
    return v[0];
}

// W lanes of a (.., d) row starting at channel j0, zero past the last channel. (Whole blocks
// copy a constant size, which compiles to one vector move instead of a memcpy call.)
inline vf load(const float* row, int64_t j0, int64_t d) {
    vf out{};
    if (j0 >= d) return out;
    if (j0 + W <= d) {
        std::memcpy(&out, row + j0, sizeof out);
    } else {
        std::memcpy(&out, row + j0, (d - j0) * sizeof(float));
    }
    return out;
}

inline void store(vf v, float* row, int64_t j0, int64_t d) {
    if (j0 >= d) return;
    if (j0 + W <= d) {
        std::memcpy(row + j0, &v, sizeof v);
    } else {
        std::memcpy(row + j0, &v, (d - j0) * sizeof(float));
    }
}

// A (b, l, k) tensor of any strides (in floats): token-major, or a transposed view of a
// (b, k, l) one (the mamba_ssm layout), read and written in place without a copy. With
// ``rows``, step t of element bi is row rows[bi * l + t] (a row is sl floats): EBC's branches
// write their outputs, and read those outputs' gradients, at their tokens' raster rows.
struct View {
    int64_t sb, sl, sc;
    const int64_t* rows = nullptr;
    int64_t l = 0;

    int64_t at(int64_t bi, int64_t t) const {
        return rows ? rows[bi * l + t] * sl : bi * sb + t * sl;
    }
};

inline vf load(const float* p, const View& v, int64_t bi, int64_t t, int64_t j0, int64_t d) {
    const float* row = p + v.at(bi, t);
    if (v.sc == 1) return load(row, j0, d);
    vf out{};
    const int64_t w = std::min<int64_t>(W, d - j0);
    for (int64_t j = 0; j < w; ++j) out[j] = row[(j0 + j) * v.sc];
    return out;
}

inline void store(vf x, float* p, const View& v, int64_t bi, int64_t t, int64_t j0,
                  int64_t d) {
    float* row = p + v.at(bi, t);
    if (v.sc == 1) return store(x, row, j0, d);
    const int64_t w = std::min<int64_t>(W, d - j0);
    for (int64_t j = 0; j < w; ++j) row[(j0 + j) * v.sc] = x[j];
}

// Each task scans G neighbouring blocks of channels together: per step it reads G * 64
// contiguous bytes of each token-major row (one line per block would be a new cache line and,
// at EBC's 2048 channels, a new page every step), and the G blocks' independent recurrences
// interleave, which hides the latency of each exp chain. Rows are also prefetched PREFETCH
// steps ahead.
constexpr int G = 4;
constexpr int64_t PREFETCH = 16;

inline void prefetch(const float* p, const View& v, int64_t bi, int64_t t, int64_t j0,
                     int64_t l, int64_t d) {
    if (t < 0 || t >= l || v.sc != 1) return;
    for (int64_t j = j0; j < std::min<int64_t>(d, j0 + G * W); j += W)
        __builtin_prefetch(p + v.at(bi, t) + j);
}

struct Shape {
    int64_t b, l, d, n, T, nck, groups;
};

// The per-channel inputs of one group of G blocks: bias and D (zero when absent), A's rows
// (A[k * G + g] for state k of block g).
struct Group {
    int64_t bi, j0;
    vf bias[G], D[G];
    std::vector<vf> A;

    Group(const Shape& s, int64_t bi_, int64_t group, const float* bias_, const float* D_,
          const float* A_)
        : bi(bi_), j0(group * G * W), bias{}, D{}, A(s.n * G) {
        for (int g = 0; g < G; ++g) {
            const int64_t j = j0 + g * W;
            if (bias_) bias[g] = load(bias_ + bi * s.d, j, s.d);
            if (D_) D[g] = load(D_ + bi * s.d, j, s.d);
            for (int64_t k = 0; k < s.n; ++k)
                A[k * G + g] = load(A_ + (bi * s.n + k) * s.d, j, s.d);
        }
    }
};

// Runs task(i, worker) for i in [0, count) on `threads` OpenMP threads, each worker a
// contiguous range of tasks in order (a fixed thread count gives the same sums bit for bit).
// OpenMP, not std::thread: the library links libgomp.so.1, which resolves to the copy torch
// already loaded, so the kernels share torch's thread pool. Threads of their own measured
// 2-4x slower inside a training step, competing with torch's spinning OpenMP workers.
template <class F>
void parallel_tasks(int64_t count, int threads, F task) {
    threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, count)));
#pragma omp parallel num_threads(threads)
    {
        const int worker = omp_get_thread_num(), used = omp_get_num_threads();
        const int64_t begin = count * worker / used, end = count * (worker + 1) / used;
        for (int64_t i = begin; i < end; ++i) task(i, worker);
    }
}

View view(const int64_t* strides, int i) {
    return {strides[3 * i], strides[3 * i + 1], strides[3 * i + 2]};
}

constexpr int64_t MAX_TAPS = 16;
constexpr int64_t CONV_STEPS = 256, CONV_BLOCKS = 16;

// The causal conv's tiles: (batch element, CONV_STEPS steps, CONV_BLOCKS blocks of channels),
// the channel groups innermost.
struct ConvTiles {
    int64_t b, l, c, tchunks, cgroups;
    ConvTiles(int64_t b_, int64_t l_, int64_t c_)
        : b(b_), l(l_), c(c_), tchunks((l_ + CONV_STEPS - 1) / CONV_STEPS),
          cgroups((c_ + CONV_BLOCKS * W - 1) / (CONV_BLOCKS * W)) {}
    int64_t count() const { return b * tchunks * cgroups; }
};

struct ConvTile {
    int64_t bi, t0, t1, j0, blocks;
    vf w[CONV_BLOCKS * MAX_TAPS], bias[CONV_BLOCKS];

    ConvTile(const ConvTiles& s, int64_t task, const float* w_, const float* bias_, int64_t k) {
        const int64_t cg = task % s.cgroups, rest = task / s.cgroups;
        bi = rest / s.tchunks;
        t0 = (rest % s.tchunks) * CONV_STEPS;
        t1 = std::min(s.l, t0 + CONV_STEPS);
        j0 = cg * CONV_BLOCKS * W;
        blocks = std::min<int64_t>(CONV_BLOCKS, (s.c - j0 + W - 1) / W);
        for (int64_t m = 0; m < blocks; ++m) {
            const int64_t lanes = std::min<int64_t>(W, s.c - j0 - m * W);
            for (int64_t i = 0; i < k; ++i) {
                vf& wi = w[m * MAX_TAPS + i];
                wi = vf{};
                for (int64_t j = 0; j < lanes; ++j) wi[j] = w_[(j0 + m * W + j) * k + i];
            }
            bias[m] = load(bias_, j0 + m * W, s.c);
        }
    }

    // pre-activation of block m at step t.
    vf pre(const float* x, int64_t t, int64_t m, int64_t c, int64_t k) const {
        vf acc = bias[m];
        for (int64_t i = std::max<int64_t>(0, k - 1 - t); i < k; ++i)
            acc += w[m * MAX_TAPS + i] * load(x + (t - k + 1 + i) * c, j0 + m * W, c);
        return acc;
    }
};

}  // namespace

extern "C" {

// Forward: y and, unless ckpt is null (no gradient wanted), the chunk checkpoints.
// strides: 5 x (b, l, channel) strides of u, delta, B, C, y. With out_rows (b x l), step t of
// element bi goes to row out_rows[bi * l + t] of y, and each run of ``branches`` consecutive
// elements adds into the same rows (y zeroed by the caller): EBC's branch merge.
void oebevseg_scan_fwd(const float* u, const float* delta, const float* bias, const float* D,
                       const float* A, const float* B, const float* C, float* y, float* ckpt,
                       const int64_t* strides, const int64_t* out_rows, int64_t branches,
                       int64_t b, int64_t l, int64_t d, int64_t n, int64_t T, int softplus,
                       int threads) {
    const Shape s{b, l, d, n, T, (l + T - 1) / T, (d + G * W - 1) / (G * W)};
    const View vu = view(strides, 0), vd = view(strides, 1), vB = view(strides, 2),
               vC = view(strides, 3);
    View vy = view(strides, 4);
    vy.rows = out_rows;
    vy.l = l;
    const bool add = branches > 1;
    // One task per (run of branches, group): a run's branches share output rows, so they go
    // one after another in the same task.
    parallel_tasks(b / branches * s.groups, threads, [&](int64_t task, int) {
        for (int64_t br = 0; br < branches; ++br) {
            const Group grp(s, task / s.groups * branches + br, task % s.groups, bias, D, A);
            const int64_t bi = grp.bi, j0 = grp.j0;
            std::vector<vf> h(n * G);
            for (int64_t t = 0; t < l; ++t) {
                if (ckpt && t % T == 0) {
                    float* ck = ckpt + (bi * s.nck + t / T) * n * d;
                    for (int64_t k = 0; k < n; ++k)
                        for (int g = 0; g < G; ++g)
                            store(h[k * G + g], ck + k * d, j0 + g * W, d);
                }
                prefetch(delta, vd, bi, t + PREFETCH, j0, l, d);
                prefetch(u, vu, bi, t + PREFETCH, j0, l, d);
                prefetch(y, vy, bi, t + PREFETCH, j0, l, d);
                vf dt[G], dtu[G], yt[G];
                for (int g = 0; g < G; ++g) {
                    const vf pre = load(delta, vd, bi, t, j0 + g * W, d) + grp.bias[g];
                    const vf ut = load(u, vu, bi, t, j0 + g * W, d);
                    dt[g] = softplus ? vsoftplus(pre) : pre;
                    dtu[g] = dt[g] * ut;
                    yt[g] = grp.D[g] * ut;
                }
                const float *Bt = B + bi * vB.sb + t * vB.sl, *Ct = C + bi * vC.sb + t * vC.sl;
                for (int64_t k = 0; k < n; ++k) {
                    const float bk = Bt[k * vB.sc], ck = Ct[k * vC.sc];
                    for (int g = 0; g < G; ++g) {
                        vf& hk = h[k * G + g];
                        hk = vexp(dt[g] * grp.A[k * G + g]) * hk + dtu[g] * bk;
                        yt[g] += ck * hk;
                    }
                }
                for (int g = 0; g < G; ++g) {
                    const int64_t j = j0 + g * W;
                    store(add ? load(y, vy, bi, t, j, d) + yt[g] : yt[g], y, vy, bi, t, j, d);
                }
            }
        }
    });
}

// Backward from g = dL/dy: du, ddelta, dA, dB, dC, and dD, dbias where not null. Each
// chunk's states are recomputed from its checkpoint, then the adjoint
// lam_t = C_t g_t + a_{t+1} lam_{t+1} runs back through it.
// strides: 9 x (b, l, channel) strides of u, delta, B, C, g, du, ddelta, dB, dC; with
// out_rows, g is read from the rows the forward wrote.
void oebevseg_scan_bwd(const float* u, const float* delta, const float* bias, const float* D,
                       const float* A, const float* B, const float* C, const float* ckpt,
                       const float* gy, float* du, float* ddelta, float* dA, float* dB,
                       float* dC, float* dD, float* dbias, const int64_t* strides,
                       const int64_t* out_rows, int64_t b, int64_t l, int64_t d, int64_t n,
                       int64_t T, int softplus, int threads) {
    const Shape s{b, l, d, n, T, (l + T - 1) / T, (d + G * W - 1) / (G * W)};
    const View vu = view(strides, 0), vd = view(strides, 1), vB = view(strides, 2),
               vC = view(strides, 3), vdu = view(strides, 5), vdd = view(strides, 6),
               vdB = view(strides, 7), vdC = view(strides, 8);
    View vg = view(strides, 4);
    vg.rows = out_rows;
    vg.l = l;
    threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, b * s.groups)));
    // dB and dC sum over every channel, so each worker adds into its own (b, l, n) copy.
    std::vector<std::vector<float>> partial(threads);
    parallel_tasks(b * s.groups, threads, [&](int64_t task, int worker) {
        auto& mine = partial[worker];
        if (mine.empty()) mine.assign(2 * b * l * n, 0.0f);
        float *pB = mine.data(), *pC = pB + b * l * n;
        const Group grp(s, task / s.groups, task % s.groups, bias, D, A);
        const int64_t bi = grp.bi, j0 = grp.j0, nG = n * G;
        // One chunk's states, decays and step sizes, recomputed from its checkpoint.
        std::vector<vf> h(nG), lam(nG), gA(nG), hs(T * nG), as(T * nG), dts(T * G);
        vf gD[G] = {}, gbias[G] = {};
        for (int64_t c = s.nck - 1; c >= 0; --c) {
            const int64_t t0 = c * T, t1 = std::min(l, t0 + T);
            const float* ck = ckpt + (bi * s.nck + c) * n * d;
            for (int64_t k = 0; k < n; ++k)
                for (int g = 0; g < G; ++g) h[k * G + g] = load(ck + k * d, j0 + g * W, d);
            for (int64_t t = t0; t < t1; ++t) {
                prefetch(delta, vd, bi, t + PREFETCH, j0, l, d);
                prefetch(u, vu, bi, t + PREFETCH, j0, l, d);
                vf* dt = &dts[(t - t0) * G];
                vf dtu[G];
                for (int g = 0; g < G; ++g) {
                    const vf pre = load(delta, vd, bi, t, j0 + g * W, d) + grp.bias[g];
                    dt[g] = softplus ? vsoftplus(pre) : pre;
                    dtu[g] = dt[g] * load(u, vu, bi, t, j0 + g * W, d);
                }
                const float* Bt = B + bi * vB.sb + t * vB.sl;
                vf *a = &as[(t - t0) * nG], *hst = &hs[(t - t0) * nG];
                for (int64_t k = 0; k < n; ++k) {
                    const float bk = Bt[k * vB.sc];
                    for (int g = 0; g < G; ++g) {
                        const int64_t i = k * G + g;
                        a[i] = vexp(dt[g] * grp.A[i]);
                        hst[i] = h[i] = a[i] * h[i] + dtu[g] * bk;
                    }
                }
            }
            for (int64_t t = t1 - 1; t >= t0; --t) {
                prefetch(gy, vg, bi, t - PREFETCH, j0, l, d);
                prefetch(du, vdu, bi, t - PREFETCH, j0, l, d);
                prefetch(ddelta, vdd, bi, t - PREFETCH, j0, l, d);
                const int64_t bc = (bi * l + t) * n;
                const vf* dt = &dts[(t - t0) * G];
                vf ut[G], gt[G], dtu[G], lb[G] = {}, qa[G] = {};
                for (int g = 0; g < G; ++g) {
                    ut[g] = load(u, vu, bi, t, j0 + g * W, d);
                    gt[g] = load(gy, vg, bi, t, j0 + g * W, d);
                    dtu[g] = dt[g] * ut[g];
                }
                const float *Bt = B + bi * vB.sb + t * vB.sl, *Ct = C + bi * vC.sb + t * vC.sl;
                const vf *ht = &hs[(t - t0) * nG], *at = &as[(t - t0) * nG];
                for (int64_t k = 0; k < n; ++k) {
                    const float bk = Bt[k * vB.sc], ck = Ct[k * vC.sc];
                    vf sc{}, sb{};
                    for (int g = 0; g < G; ++g) {
                        const int64_t i = k * G + g;
                        lam[i] += gt[g] * ck;                          // lam_t
                        sc += gt[g] * ht[i];
                        lb[g] += lam[i] * bk;
                        sb += lam[i] * dtu[g];
                        const vf q = (ht[i] - dtu[g] * bk) * lam[i];   // lam_t a_t h_{t-1}
                        qa[g] += q * grp.A[i];
                        gA[i] += q * dt[g];
                        lam[i] *= at[i];                               // a_t lam_t, for t - 1
                    }
                    pC[bc + k] += hsum(sc);  // dC_t, dB_t: sums over channels
                    pB[bc + k] += hsum(sb);
                }
                for (int g = 0; g < G; ++g) {
                    // softplus'(pre) = sigmoid(pre) = 1 - exp(-softplus(pre)).
                    const vf gpre =
                        (qa[g] + ut[g] * lb[g]) * (softplus ? 1.0f - vexp(-dt[g]) : vf{} + 1.0f);
                    store(dt[g] * lb[g] + grp.D[g] * gt[g], du, vdu, bi, t, j0 + g * W, d);
                    store(gpre, ddelta, vdd, bi, t, j0 + g * W, d);
                    gD[g] += gt[g] * ut[g];
                    gbias[g] += gpre;
                }
            }
        }
        for (int g = 0; g < G; ++g) {
            const int64_t j = j0 + g * W;
            for (int64_t k = 0; k < n; ++k) store(gA[k * G + g], dA + (bi * n + k) * d, j, d);
            if (dD) store(gD[g], dD + bi * d, j, d);
            if (dbias) store(gbias[g], dbias + bi * d, j, d);
        }
    });
    for (int64_t bi = 0; bi < b; ++bi) {
        for (int64_t t = 0; t < l; ++t) {
            for (int64_t k = 0; k < n; ++k) {
                const int64_t i = (bi * l + t) * n + k;
                float sB = 0.0f, sC = 0.0f;
                for (const auto& p : partial) {
                    if (p.empty()) continue;
                    sB += p[i];
                    sC += p[b * l * n + i];
                }
                dB[bi * vdB.sb + t * vdB.sl + k * vdB.sc] = sB;
                dC[bi * vdC.sb + t * vdC.sl + k * vdC.sc] = sC;
            }
        }
    }
}

// EBC's causal depthwise conv1d along the tokens, then SiLU:
//   pre_t = bias + sum_i w_i x_{t-k+1+i}  (x_t = 0 for t < 0),   out_t = silu(pre_t)
// x, out, g, gx (b, l, c) contiguous; w, gw (c, k); bias, gbias (c). No recurrence, so a task
// is a tile of CONV_STEPS steps x CONV_BLOCKS blocks of channels, read row by row. The
// backward recomputes pre from x.
void oebevseg_causal_conv_fwd(const float* x, const float* w, const float* bias, float* out,
                              int64_t b, int64_t l, int64_t c, int64_t k, int threads) {
    const ConvTiles tiles(b, l, c);
    parallel_tasks(tiles.count(), threads, [&](int64_t task, int) {
        const ConvTile tile(tiles, task, w, bias, k);
        const float* xb = x + tile.bi * l * c;
        for (int64_t t = tile.t0; t < tile.t1; ++t) {
            for (int64_t m = 0; m < tile.blocks; ++m) {
                const vf p = tile.pre(xb, t, m, c, k);
                store(p * vsigmoid(p), out + (tile.bi * l + t) * c, tile.j0 + m * W, c);
            }
        }
    });
}

void oebevseg_causal_conv_bwd(const float* x, const float* w, const float* bias, const float* g,
                              float* gx, float* gw, float* gbias, int64_t b, int64_t l,
                              int64_t c, int64_t k, int threads) {
    const ConvTiles tiles(b, l, c);
    // Each tile's weight and bias gradients, added up in tile order afterwards.
    std::vector<float> part_w(tiles.count() * CONV_BLOCKS * W * (k + 1), 0.0f);
    parallel_tasks(tiles.count(), threads, [&](int64_t task, int) {
        const ConvTile tile(tiles, task, w, bias, k);
        const float* xb = x + tile.bi * l * c;
        const int64_t nb = tile.blocks, steps = std::min(l, tile.t1 + k - 1) - tile.t0;
        // dL/dpre for this tile's steps and the k - 1 after it (their taps reach back here).
        std::vector<vf> gp(steps * nb);
        for (int64_t s = 0; s < steps; ++s) {
            const int64_t t = tile.t0 + s;
            for (int64_t m = 0; m < nb; ++m) {
                const vf p = tile.pre(xb, t, m, c, k), sg = vsigmoid(p);
                gp[s * nb + m] = load(g + (tile.bi * l + t) * c, tile.j0 + m * W, c) * sg *
                                 (1.0f + p * (1.0f - sg));
            }
        }
        std::vector<vf> dw(nb * (k + 1));  // k taps and the bias per block
        for (int64_t t = tile.t0; t < tile.t1; ++t) {
            const int64_t s = t - tile.t0;
            for (int64_t m = 0; m < nb; ++m) {
                const int64_t j = tile.j0 + m * W;
                vf acc{};
                for (int64_t i = std::max<int64_t>(0, s + k - steps); i < k; ++i)
                    acc += tile.w[m * MAX_TAPS + i] * gp[(s + k - 1 - i) * nb + m];
                store(acc, gx + (tile.bi * l + t) * c, j, c);
                const vf gpt = gp[s * nb + m];
                for (int64_t i = std::max<int64_t>(0, k - 1 - t); i < k; ++i)
                    dw[m * (k + 1) + i] += gpt * load(xb + (t - k + 1 + i) * c, j, c);
                dw[m * (k + 1) + k] += gpt;
            }
        }
        float* mine = &part_w[task * CONV_BLOCKS * W * (k + 1)];
        for (int64_t m = 0; m < nb; ++m)
            for (int64_t i = 0; i <= k; ++i)
                for (int j = 0; j < W; ++j)
                    mine[(m * W + j) * (k + 1) + i] = dw[m * (k + 1) + i][j];
    });
    std::fill(gw, gw + c * k, 0.0f);
    std::fill(gbias, gbias + c, 0.0f);
    for (int64_t task = 0; task < tiles.count(); ++task) {
        const int64_t j0 = (task % tiles.cgroups) * CONV_BLOCKS * W;
        const float* part = &part_w[task * CONV_BLOCKS * W * (k + 1)];
        for (int64_t j = j0; j < std::min(c, j0 + CONV_BLOCKS * W); ++j) {
            for (int64_t i = 0; i < k; ++i) gw[j * k + i] += part[(j - j0) * (k + 1) + i];
            gbias[j] += part[(j - j0) * (k + 1) + k];
        }
    }
}

// The library's interface version, checked by the loader.
int oebevseg_scan_abi() { return 5; }

}  // extern "C"

// Mamba's selective scan for EBC, fused: one pass over the sequence per block of W channels
// (vec.h), the state (n x W) kept in cache, every per-step quantity computed in registers.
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
// library (no Python or torch headers) with causal_conv.cpp, called through ctypes, which
// releases the GIL.

#include "vec.h"

namespace {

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
        std::vector<vf> h(nG), h0(nG), lam(nG), gA(nG), hs(T * nG), as(T * nG), dts(T * G),
            sigs(T * G);
        vf gD[G] = {}, gbias[G] = {};
        for (int64_t c = s.nck - 1; c >= 0; --c) {
            const int64_t t0 = c * T, t1 = std::min(l, t0 + T);
            const float* ck = ckpt + (bi * s.nck + c) * n * d;
            for (int64_t k = 0; k < n; ++k)
                for (int g = 0; g < G; ++g) h[k * G + g] = load(ck + k * d, j0 + g * W, d);
            std::copy(h.begin(), h.end(), h0.begin());  // h_{t0 - 1}, for the first step
            for (int64_t t = t0; t < t1; ++t) {
                prefetch(delta, vd, bi, t + PREFETCH, j0, l, d);
                prefetch(u, vu, bi, t + PREFETCH, j0, l, d);
                vf* dt = &dts[(t - t0) * G];
                vf* sig = &sigs[(t - t0) * G];
                vf dtu[G];
                for (int g = 0; g < G; ++g) {
                    const vf pre = load(delta, vd, bi, t, j0 + g * W, d) + grp.bias[g];
                    dt[g] = softplus ? vsoftplus(pre) : pre;
                    // softplus'(pre) = sigmoid(pre), from pre itself: 1 - exp(-softplus(pre))
                    // cancels to nothing for very negative pre.
                    sig[g] = softplus ? vsigmoid(pre) : vf{} + 1.0f;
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
                const vf* hprev = t > t0 ? &hs[(t - 1 - t0) * nG] : h0.data();
                for (int64_t k = 0; k < n; ++k) {
                    const float bk = Bt[k * vB.sc], ck = Ct[k * vC.sc];
                    vf sc{}, sb{};
                    for (int g = 0; g < G; ++g) {
                        const int64_t i = k * G + g;
                        lam[i] += gt[g] * ck;                          // lam_t
                        sc += gt[g] * ht[i];
                        lb[g] += lam[i] * bk;
                        sb += lam[i] * dtu[g];
                        // lam_t a_t h_{t-1}, from h_{t-1} itself: h_t - dt u B cancels to
                        // rounding noise where a_t underflows.
                        const vf q = at[i] * hprev[i] * lam[i];
                        qa[g] += q * grp.A[i];
                        gA[i] += q * dt[g];
                        lam[i] *= at[i];                               // a_t lam_t, for t - 1
                    }
                    pC[bc + k] += hsum(sc);  // dC_t, dB_t: sums over channels
                    pB[bc + k] += hsum(sb);
                }
                for (int g = 0; g < G; ++g) {
                    const vf gpre = (qa[g] + ut[g] * lb[g]) * sigs[(t - t0) * G + g];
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

// The library's interface version, checked by the loader.
int oebevseg_scan_abi() { return 5; }

// Floats per block (vec.h's W), which the tests check against the CPU's vector registers.
int oebevseg_vector_width() { return W; }

}  // extern "C"

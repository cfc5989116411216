// Shared by the CPU kernels (scan.cpp, causal_conv.cpp): a vector of 16 floats, exp /
// softplus / sigmoid on it, loads and stores of channel blocks, strided (b, l, k) views, and
// the OpenMP task loop. Everything here is internal to each kernel file (an anonymous
// namespace), so the library exports only the extern "C" functions.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include <omp.h>

namespace {

// Channels per block: one vector register of the CPU the library is built for (-march=native).
// W floats are one value (GCC/Clang vector extensions). A value wider than the registers is
// legal but GCC 12 lowers its comparisons and selects lane by lane: with W = 16 on an
// AVX2-only CPU the scan's exp would run scalar.
#if defined(__AVX512F__)
constexpr int W = 16;
#elif defined(__AVX__)
constexpr int W = 8;
#else
constexpr int W = 4;  // SSE, NEON
#endif
typedef float vf __attribute__((vector_size(W * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(W * sizeof(int32_t))));
// The same vector at a float's alignment (and allowed to alias floats): a whole block loaded
// or stored in one unaligned move.
typedef float vfu
    __attribute__((vector_size(W * sizeof(float)), aligned(alignof(float)), may_alias));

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

// The sum of the lanes, as a tree (halves added pairwise; a plain loop would add them one by
// one: float addition is not associative, so the compiler keeps the order).
inline float hsum(vf v) {
    float a[W];
    std::memcpy(a, &v, sizeof v);
    for (int half = W / 2; half > 0; half /= 2)
        for (int i = 0; i < half; ++i) a[i] += a[i + half];
    return a[0];
}

// W lanes of a (.., d) row starting at channel j0, zero past the last channel. A whole block
// is one unaligned vector move (vfu); only a partial last block is copied lane by lane.
inline vf load(const float* row, int64_t j0, int64_t d) {
    if (j0 + W <= d) return *reinterpret_cast<const vfu*>(row + j0);
    vf out{};
    if (j0 < d) std::memcpy(&out, row + j0, (d - j0) * sizeof(float));
    return out;
}

inline void store(vf v, float* row, int64_t j0, int64_t d) {
    if (j0 + W <= d) {
        *reinterpret_cast<vfu*>(row + j0) = v;
    } else if (j0 < d) {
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

}  // namespace

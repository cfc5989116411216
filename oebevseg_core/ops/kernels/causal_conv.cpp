// EBC's causal depthwise conv1d + SiLU (the layer in front of the selective scan), forward
// and backward, on the vector helpers of vec.h. Built into the same library as scan.cpp by
// oebevseg_core/ops/cpu_kernels.py.

#include "vec.h"

namespace {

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
}  // extern "C"

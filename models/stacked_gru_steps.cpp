// The sequential loops of models/stacked_gru.py (forward and backward over the steps), compiled: the
// same arithmetic as its Python loops, without an interpreter and a dispatch between the operations of a
// step. Built once per machine by torch.utils.cpp_extension.load (stacked_gru.compiled_steps); where it
// cannot be built, the Python loops run instead, to the same numbers up to float rounding (tests compare
// both with torch.nn.GRU).
//
// Layout: P GRUs with hidden size H, B sequences each, S steps, G = 3H (gates r, z, n, nn.GRU's order);
// a "row" is one sequence of one GRU, R = P * B rows, GRU p's rows are p * B .. p * B + B - 1.
// Every tensor is float32 and contiguous (checked).
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <utility>

namespace {

constexpr float SIGMOID_FLOOR = 80.0f;  // sigmoid(-80) = 1.8e-35; exp(80) = 5.5e34 is finite

void check(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.is_contiguous(), name, " must be contiguous float32");
}

}  // namespace

// g [S, P, B, G]: on entry each step's base (the r, z input projections plus b_hr, b_hz; b_hn in the n
// slot), on return r_t and z_t after the sigmoid and W_hn h_{t-1} + b_hn. gi_n [K, P, B, H]: the n input
// projection of the K real steps; tail_n [P, B, H]: b_in, the n input past step K. w [P, H, G]: each
// W_hh transposed. hs [S + 1, P, B, H]: hs[0] = h_0 on entry, h_t after. n [S, P, B, H]: n_t.
void forward_steps(at::Tensor g, const at::Tensor& gi_n, const at::Tensor& tail_n, const at::Tensor& w,
                   at::Tensor hs, at::Tensor n, int64_t k) {
  check(g, "g"); check(gi_n, "gi_n"); check(tail_n, "tail_n"); check(w, "w"); check(hs, "hs"); check(n, "n");
  const int64_t S = g.size(0), G = g.size(-1), H = G / 3, R = g.numel() / (S * G);
  const float* pin = gi_n.data_ptr<float>();
  const float* ptail = tail_n.data_ptr<float>();
  float* ph = hs.data_ptr<float>();
  float* pg = g.data_ptr<float>();
  float* pn = n.data_ptr<float>();
  for (int64_t t = 0; t < S; ++t) {
    g.select(0, t).baddbmm_(hs.select(0, t), w);  // + W_h h_{t-1}: all three gates, every row
    const float* in_n = t < k ? pin + t * R * H : ptail;
    for (int64_t r = 0; r < R; ++r) {
      const float* __restrict h = ph + (t * R + r) * H;
      float* __restrict h1 = ph + ((t + 1) * R + r) * H;
      float* __restrict gr = pg + (t * R + r) * G;
      float* __restrict nr = pn + (t * R + r) * H;
      const float* __restrict xn = in_n + r * H;
      // one operation per loop, so that each vectorises (exp and tanh included, with -ffast-math).
      // The sigmoid's argument is clamped at -SIGMOID_FLOOR: below -88 exp(-x) is inf, and -ffast-math's
      // division by 1 + inf is NaN, not 0 (the whole network then NaN: the paper's raw GSAP scores reach
      // that in the first batch); there the sigmoid is below 2e-35 either way.
      for (int64_t j = 0; j < 2 * H; ++j) gr[j] = 1.0f / (1.0f + std::exp(-std::max(gr[j], -SIGMOID_FLOOR)));  // r, z
      for (int64_t j = 0; j < H; ++j) nr[j] = xn[j] + gr[j] * gr[2 * H + j];
      for (int64_t j = 0; j < H; ++j) nr[j] = std::tanh(nr[j]);
      for (int64_t j = 0; j < H; ++j) h1[j] = nr[j] + gr[H + j] * (h[j] - nr[j]);  // (1 - z) n + z h
    }
  }
}

// dout [S, P, B, H]: each step's output gradient. hs, g, n: as forward_steps left them. w_hh [P, G, H].
// dgh [S, P, B, G] out: dL/d(W_h h_{t-1} + b_h) for the gates r, z, n; dan [S, P, B, H] out: dL/da_n, the
// n pre-activation's gradient.
void backward_steps(const at::Tensor& dout, const at::Tensor& hs, const at::Tensor& g, const at::Tensor& n,
                    const at::Tensor& w_hh, at::Tensor dgh, at::Tensor dan) {
  check(dout, "dout"); check(hs, "hs"); check(g, "g"); check(n, "n"); check(w_hh, "w_hh");
  check(dgh, "dgh"); check(dan, "dan");
  const int64_t S = g.size(0), G = g.size(-1), H = G / 3, R = g.numel() / (S * G);
  const int64_t P = w_hh.size(0), B = R / P;
  const float* pd = dout.data_ptr<float>();
  const float* ph = hs.data_ptr<float>();
  const float* pg = g.data_ptr<float>();
  const float* pn = n.data_ptr<float>();
  float* pdg = dgh.data_ptr<float>();
  float* pda = dan.data_ptr<float>();
  at::Tensor dh = dout.select(0, S - 1).clone(), next = at::empty_like(dh);  // dL/dh_t, [P, B, H]
  for (int64_t t = S - 1; t >= 0; --t) {
    const float* pdh = dh.data_ptr<float>();
    float* pnext = next.data_ptr<float>();
    for (int64_t r = 0; r < R; ++r) {
      const float* __restrict gr = pg + (t * R + r) * G;
      const float* __restrict nr = pn + (t * R + r) * H;
      const float* __restrict hp = ph + (t * R + r) * H;  // h_{t-1}
      const float* __restrict d = pdh + r * H;
      float* __restrict dg = pdg + (t * R + r) * G;
      float* __restrict da = pda + (t * R + r) * H;
      for (int64_t j = 0; j < H; ++j) {
        const float rr = gr[j], z = gr[H + j], gn = gr[2 * H + j], nn = nr[j];
        const float a = d[j] * (1.0f - z) * (1.0f - nn * nn);  // dL/da_n = dh (1 - z)(1 - n^2)
        da[j] = a;
        dg[j] = a * gn * rr * (1.0f - rr);                  // dL/da_r = dL/da_n (W_hn h + b_hn) r (1 - r)
        dg[H + j] = d[j] * (hp[j] - nn) * z * (1.0f - z);  // dL/da_z = dh (h - n) z (1 - z)
        dg[2 * H + j] = a * rr;                              // dL/d(W_hn h + b_hn) = dL/da_n r
      }
      if (t > 0) {  // the output's own gradient + dh z; the product with W_h is added below for all rows
        const float* __restrict dp = pd + ((t - 1) * R + r) * H;
        float* __restrict o = pnext + r * H;
        for (int64_t j = 0; j < H; ++j) o[j] = dp[j] + d[j] * gr[H + j];
      }
    }
    if (t > 0) {  // dL/dh_{t-1} = dout_{t-1} + dh z + dL/d(W_h h + b_h) W_h
      next.baddbmm_(dgh.select(0, t).view({P, B, G}), w_hh);
      std::swap(dh, next);
    }
  }
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward_steps", &forward_steps, "the forward recurrence over every step");
  m.def("backward_steps", &backward_steps, "the backward recurrence over every step");
}

// CPU kernels of nassd::soft_argmin_depth (DPSNet's soft-argmin at image resolution, DESIGN §3.5)
// and of its backward op. With l_k the cost of plane k upsampled bilinearly to an image pixel,
// p_k = softmax_k(l_k), w_k = 1 / z_k and E = sum_k p_k w_k, the depth is 1 / max(E, floor).
//
// Nothing of size (B,D,H,W) is stored. Work goes by bands: the image rows [f i, f i + f) read
// the low-resolution rows i and i + 1 only, so each band first interpolates those two rows of
// every plane along the image's width (2 D W values), and each image row of the band is then
// one multiply-add per plane and pixel; its D W exponentials are kept in a scratch row and
// serve the sum, the expectation and (backward) the gradient. The backward gathers dL/dl_k of
// the band into the two horizontally interpolated rows (the adjoint of the vertical step) and
// scatters them to the taps once per band (the adjoint of the horizontal step). Band i writes
// the low-resolution rows i and i + 1 only, so the bands of even i run in parallel, then those
// of odd i, and no two threads ever write the same element (no atomics, the same result for
// any number of threads).
#include "ops/soft_argmin_depth.h"
#include "ops/cpu/isa_clones.h"

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace nassd {
namespace {

// exp(x) for x <= 0 (softmax terms l - max), as a branch-free loop body the compiler vectorises
// (std::exp is a scalar library call): x = n ln2 + r with |r| <= ln2 / 2, exp(r) by its Taylor
// series to r^7 (relative error < 1e-8, below float's 6e-8), 2^n assembled in the exponent bits.
// Below 2^-125 the result is 0: next to the softmax's largest term, 1, it is invisible.
inline float exp_nonpositive(float x) {
  // Round to nearest by adding and subtracting 1.5 * 2^23 (no rounding instruction in SSE2).
  const float n = (x * 1.44269504088896341f + 12582912.f) - 12582912.f;
  const float r = (x - n * 0.693359375f) + n * 2.12194440e-4f;  // ln2 in two parts (Cody-Waite)
  float p = 1.f / 5040.f;
  p = p * r + 1.f / 720.f;
  p = p * r + 1.f / 120.f;
  p = p * r + 1.f / 24.f;
  p = p * r + 1.f / 6.f;
  p = p * r + 0.5f;
  p = p * r + 1.f;
  p = p * r + 1.f;
  // Integer selects only: a float comparison may trap, which keeps the loop from vectorising.
  const int32_t ni = static_cast<int32_t>(n);
  const int32_t keep = ni >= -125 ? -1 : 0;  // exp(x) < 2^-125 is dropped (x < -86.6)
  const int32_t bits = ((ni < -126 ? -126 : ni) + 127) << 23;
  // memcpy, not C++20's std::bit_cast: torch 2.11's headers build as C++17. Compilers turn it into
  // a register move, so the loop still vectorises.
  const int32_t scale_bits = bits & keep;
  float scale;
  std::memcpy(&scale, &scale_bits, sizeof scale);
  return p * scale;
}
inline double exp_nonpositive(double x) { return std::exp(x); }

// One sample's planes and the horizontal taps shared by every row, with a band's scratch.
template <typename scalar_t, typename T>
struct Band {
  const scalar_t* cost;  // (D,h,w) of one sample
  const T* inv;          // (D) inverse depths of that sample
  int64_t D, h, w, W;
  const std::vector<Tap<T>>& taps_u;  // one per image column
  std::vector<T> top, bottom;  // (D,W): rows i0 and i1 of every plane, interpolated along u
  std::vector<T> e;            // (D,W): exp(l_k - m) of the current image row
  std::vector<T> m, s, E;      // (W): max, sum of exponentials and expectation per pixel

  Band(const std::vector<Tap<T>>& taps, int64_t D_, int64_t h_, int64_t w_)
      : cost(nullptr), inv(nullptr), D(D_), h(h_), w(w_), W(static_cast<int64_t>(taps.size())),
        taps_u(taps), top(D_ * W), bottom(D_ * W), e(D_ * W), m(W), s(W), E(W) {}

  // Interpolates the low-resolution rows i0 and i1 of every plane along the width.
  NASSD_ISA_CLONES void load(int64_t i0, int64_t i1) {
    for (int64_t k = 0; k < D; ++k) {
      const scalar_t* r0 = cost + (k * h + i0) * w;
      const scalar_t* r1 = cost + (k * h + i1) * w;
      T* t0 = top.data() + k * W;
      T* t1 = bottom.data() + k * W;
      for (int64_t U = 0; U < W; ++U) {
        const Tap<T>& tx = taps_u[U];
        t0[U] = static_cast<T>(r0[tx.i0]) * (1 - tx.t) + static_cast<T>(r0[tx.i1]) * tx.t;
        t1[U] = static_cast<T>(r1[tx.i0]) * (1 - tx.t) + static_cast<T>(r1[tx.i1]) * tx.t;
      }
    }
  }

  // The softmax of one image row at vertical weight t: e = exp(l - m), s, and E = sum e w / s.
  // The rows are distinct buffers (__restrict): the loops over U vectorise.
  NASSD_ISA_CLONES void statistics(T t) {
    T* __restrict mp = m.data();
    T* __restrict sp = s.data();
    T* __restrict Ep = E.data();
    std::fill(mp, mp + W, -std::numeric_limits<T>::infinity());
    std::fill(sp, sp + W, T(0));
    std::fill(Ep, Ep + W, T(0));
    for (int64_t k = 0; k < D; ++k) {
      const T* __restrict t0 = top.data() + k * W;
      const T* __restrict t1 = bottom.data() + k * W;
      T* __restrict l = e.data() + k * W;
      for (int64_t U = 0; U < W; ++U) {
        const T v = t0[U] * (1 - t) + t1[U] * t;
        const T old = mp[U];
        l[U] = v;
        mp[U] = v > old ? v : old;
      }
    }
    for (int64_t k = 0; k < D; ++k) {
      T* __restrict ek = e.data() + k * W;
      const T wk = inv[k];
      for (int64_t U = 0; U < W; ++U) {
        const T x = exp_nonpositive(ek[U] - mp[U]);
        ek[U] = x;
        sp[U] += x;
        Ep[U] += x * wk;
      }
    }
    for (int64_t U = 0; U < W; ++U) Ep[U] /= sp[U];
  }

  // After statistics(t) of image row g (W upstream gradients): dL/dl_k = a e_k (w_k - E) with
  // a = dL/dE / s, added to the band's dL/d(top) with weight 1 - t and dL/d(bottom) with t.
  NASSD_ISA_CLONES void row_gradient(const T* g, T t, T floor, T* g_top, T* g_bottom) {
    T* __restrict a = s.data();  // s becomes a = dL/dE / s
    const T* __restrict Ep = E.data();
    for (int64_t U = 0; U < W; ++U) {
      const T Eu = Ep[U];
      a[U] = Eu > floor ? -g[U] / (Eu * Eu * a[U]) : T(0);
    }
    for (int64_t k = 0; k < D; ++k) {
      const T* __restrict ek = e.data() + k * W;
      T* __restrict gt = g_top + k * W;
      T* __restrict gb = g_bottom + k * W;
      const T wk = inv[k];
      for (int64_t U = 0; U < W; ++U) {
        const T gl = a[U] * ek[U] * (wk - Ep[U]);
        gt[U] += gl * (1 - t);
        gb[U] += gl * t;
      }
    }
  }

  // The adjoint of load: the band's dL/d(top), dL/d(bottom) to the taps of the low-resolution
  // rows i0 and i1 of every plane of grad_cost (D,h,w).
  NASSD_ISA_CLONES void scatter(const T* g_top, const T* g_bottom, int64_t i0, int64_t i1,
                                T* grad_cost) const {
    for (int64_t k = 0; k < D; ++k) {
      T* r0 = grad_cost + (k * h + i0) * w;
      T* r1 = grad_cost + (k * h + i1) * w;
      const T* gt = g_top + k * W;
      const T* gb = g_bottom + k * W;
      for (int64_t U = 0; U < W; ++U) {
        const Tap<T>& tx = taps_u[U];
        r0[tx.i0] += gt[U] * (1 - tx.t);
        r0[tx.i1] += gt[U] * tx.t;
        r1[tx.i0] += gb[U] * (1 - tx.t);
        r1[tx.i1] += gb[U] * tx.t;
      }
    }
  }
};

// 1% of the smallest finite plane's inverse depth (inf when every plane is at infinity).
template <typename T>
T inverse_floor(const T* inv, int64_t D) {
  T smallest = std::numeric_limits<T>::infinity();
  for (int64_t k = 0; k < D; ++k)
    if (inv[k] > 0) smallest = std::min(smallest, inv[k]);
  return smallest * static_cast<T>(kSoftArgminFloor);
}

template <typename T>
std::vector<Tap<T>> column_taps(int64_t W, int64_t factor, int64_t w) {
  std::vector<Tap<T>> taps(W);
  for (int64_t U = 0; U < W; ++U) taps[U] = upsample_tap<T>(U, factor, w);
  return taps;
}

at::ScalarType opmath_of(const at::Tensor& cost) {
  return cost.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
}

at::Tensor soft_argmin_depth_cpu(const at::Tensor& cost_in, const at::Tensor& depths_in,
                                 int64_t factor) {
  const int64_t D = check_soft_argmin_inputs(cost_in, depths_in, factor);
  const at::Tensor cost = cost_in.contiguous();
  const at::Tensor inv = depths_in.to(opmath_of(cost)).reciprocal().contiguous();
  const int64_t B = cost.size(0), h = cost.size(3), w = cost.size(4), H = factor * h, W = factor * w;
  at::Tensor depth = at::empty({B, 1, H, W}, cost.options().dtype(opmath_of(cost)));
  if (depth.numel() == 0) return depth;
  TORCH_CHECK(D > 0, "soft_argmin_depth: cost has no planes (D = 0)");
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_depth_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const std::vector<Tap<T>> taps_u = column_taps<T>(W, factor, w);
    const scalar_t* cp = cost.const_data_ptr<scalar_t>();
    const T* ip = inv.const_data_ptr<T>();
    T* dp = depth.mutable_data_ptr<T>();
    at::parallel_for(0, B * h, 1, [&](int64_t begin, int64_t end) {
      Band<scalar_t, T> band(taps_u, D, h, w);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t b = item / h, i = item % h;
        band.cost = cp + b * D * h * w;
        band.inv = ip + b * D;
        const Tap<T> first = upsample_tap<T>(i * factor, factor, h);
        band.load(first.i0, first.i1);
        const T floor = inverse_floor(band.inv, D);
        for (int64_t V = i * factor; V < (i + 1) * factor; ++V) {
          band.statistics(upsample_tap<T>(V, factor, h).t);
          T* out = dp + (b * H + V) * W;
          for (int64_t U = 0; U < W; ++U) out[U] = T(1) / std::max(band.E[U], floor);
        }
      }
    });
  });
  return depth;
}

// depth = 1 / max(E, floor): dL/dE = -g depth^2 where E > floor, 0 where the floor holds.
// dE/dl_k = p_k (w_k - E), so dL/dl_k = a exp(l_k - m) (w_k - E) with a = dL/dE / s; l_k is
// bilinear in the four taps, so dL/dl_k goes to them with the bilinear weights.
at::Tensor soft_argmin_depth_backward_cpu(const at::Tensor& grad_in, const at::Tensor& cost_in,
                                          const at::Tensor& depths_in, int64_t factor) {
  const int64_t D = check_soft_argmin_inputs(cost_in, depths_in, factor);
  const int64_t B = cost_in.size(0), h = cost_in.size(3), w = cost_in.size(4), H = factor * h,
                W = factor * w;
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == 1 &&
                  grad_in.size(2) == H && grad_in.size(3) == W,
              "_soft_argmin_depth_backward: grad must be (B,1,H,W) = (", B, ",1,", H, ",", W,
              "), got ", grad_in.sizes());
  TORCH_CHECK(grad_in.device() == cost_in.device(),
              "_soft_argmin_depth_backward: grad must be on the device of cost, ", cost_in.device());
  const at::Tensor cost = cost_in.contiguous();
  const at::ScalarType opmath = opmath_of(cost);
  const at::Tensor inv = depths_in.to(opmath).reciprocal().contiguous();
  const at::Tensor grad = grad_in.to(opmath).contiguous();
  at::Tensor grad_cost = at::zeros(cost.sizes(), cost.options().dtype(opmath));
  if (grad_cost.numel() == 0) return grad_cost.to(cost.scalar_type());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_depth_backward_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const std::vector<Tap<T>> taps_u = column_taps<T>(W, factor, w);
    const scalar_t* cp = cost.const_data_ptr<scalar_t>();
    const T* ip = inv.const_data_ptr<T>();
    const T* gp = grad.const_data_ptr<T>();
    T* gcp = grad_cost.mutable_data_ptr<T>();
    const int64_t bands = (h + 1) / 2;  // bands of one parity per sample (at most)
    for (int64_t parity = 0; parity < 2; ++parity) {
      at::parallel_for(0, B * bands, 1, [&](int64_t begin, int64_t end) {
        Band<scalar_t, T> band(taps_u, D, h, w);
        // dL/d(top), dL/d(bottom) of the band: the vertical step's adjoint, summed over its rows.
        std::vector<T> g_top(D * W), g_bottom(D * W);
        for (int64_t item = begin; item < end; ++item) {
          const int64_t b = item / bands, i = 2 * (item % bands) + parity;
          if (i >= h) continue;
          band.cost = cp + b * D * h * w;
          band.inv = ip + b * D;
          const Tap<T> first = upsample_tap<T>(i * factor, factor, h);
          band.load(first.i0, first.i1);
          const T floor = inverse_floor(band.inv, D);
          std::fill(g_top.begin(), g_top.end(), T(0));
          std::fill(g_bottom.begin(), g_bottom.end(), T(0));
          for (int64_t V = i * factor; V < (i + 1) * factor; ++V) {
            const T t = upsample_tap<T>(V, factor, h).t;
            band.statistics(t);
            band.row_gradient(gp + (b * H + V) * W, t, floor, g_top.data(), g_bottom.data());
          }
          band.scatter(g_top.data(), g_bottom.data(), first.i0, first.i1, gcp + b * D * h * w);
        }
      });
    }
  });
  return grad_cost.to(cost.scalar_type());
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CPU, m) {
  m.impl("soft_argmin_depth", &nassd::soft_argmin_depth_cpu);
  m.impl("_soft_argmin_depth_backward", &nassd::soft_argmin_depth_backward_cpu);
}

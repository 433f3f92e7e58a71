// CPU kernels of nassd::soft_argmin_depth (DPSNet's soft-argmin at image resolution, DESIGN §3.5)
// and of its backward op. With l_k the cost of plane k upsampled bilinearly to an image pixel,
// p_k = softmax_k(l_k), w_k = 1 / z_k and E = sum_k p_k w_k, the depth is 1 / max(E, floor).
//
// Nothing of size (B,D,H,W) is stored: each image row keeps only its per-pixel max, sum and
// expectation while the planes are walked (twice forward: max, then sum; three times backward:
// max, sum, gradient), and the upsampled cost is recomputed from the four taps every time.
// The backward scatters dL/dl_k into the taps (the adjoint of the upsampling): image rows
// [f i, f i + f) write the low-resolution rows i and i + 1 only, so the bands of even i run in
// parallel, then those of odd i, and no two threads ever write the same element (no atomics,
// the same result for any number of threads).
#include "ops/soft_argmin_depth.h"

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace nassd {
namespace {

// One sample's planes and the horizontal taps shared by every row.
template <typename scalar_t, typename T>
struct Planes {
  const scalar_t* cost;  // (D,h,w) of one sample
  const T* inv;          // (D) inverse depths of that sample
  int64_t D, h, w;
  const std::vector<Tap<T>>& taps_u;  // one per image column

  // l_k at every pixel of the image row with vertical tap ty, written to l[0..W).
  void row(int64_t k, const Tap<T>& ty, T* l) const {
    const scalar_t* r0 = cost + (k * h + ty.i0) * w;
    const scalar_t* r1 = cost + (k * h + ty.i1) * w;
    for (size_t U = 0; U < taps_u.size(); ++U) {
      const Tap<T>& tx = taps_u[U];
      const T top = static_cast<T>(r0[tx.i0]) * (1 - tx.t) + static_cast<T>(r0[tx.i1]) * tx.t;
      const T bottom = static_cast<T>(r1[tx.i0]) * (1 - tx.t) + static_cast<T>(r1[tx.i1]) * tx.t;
      l[U] = top * (1 - ty.t) + bottom * ty.t;
    }
  }

  // The softmax statistics of one image row: max m, sum s = sum_k exp(l_k - m) and the
  // expectation E = sum_k exp(l_k - m) w_k / s. l is scratch of W values.
  void statistics(const Tap<T>& ty, T* l, T* m, T* s, T* E) const {
    const size_t W = taps_u.size();
    std::fill(m, m + W, -std::numeric_limits<T>::infinity());
    std::fill(s, s + W, T(0));
    std::fill(E, E + W, T(0));
    for (int64_t k = 0; k < D; ++k) {
      row(k, ty, l);
      for (size_t U = 0; U < W; ++U) m[U] = std::max(m[U], l[U]);
    }
    for (int64_t k = 0; k < D; ++k) {
      row(k, ty, l);
      for (size_t U = 0; U < W; ++U) {
        const T e = std::exp(l[U] - m[U]);
        s[U] += e;
        E[U] += e * inv[k];
      }
    }
    for (size_t U = 0; U < W; ++U) E[U] /= s[U];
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
    at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
      std::vector<T> l(W), m(W), s(W), E(W);
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / H, V = r % H;
        const Planes<scalar_t, T> planes{cp + b * D * h * w, ip + b * D, D, h, w, taps_u};
        planes.statistics(upsample_tap<T>(V, factor, h), l.data(), m.data(), s.data(), E.data());
        const T floor = inverse_floor(ip + b * D, D);
        T* out = dp + r * W;
        for (int64_t U = 0; U < W; ++U) out[U] = T(1) / std::max(E[U], floor);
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
        std::vector<T> l(W), m(W), s(W), E(W);
        for (int64_t item = begin; item < end; ++item) {
          const int64_t b = item / bands, i = 2 * (item % bands) + parity;
          if (i >= h) continue;
          const Planes<scalar_t, T> planes{cp + b * D * h * w, ip + b * D, D, h, w, taps_u};
          const T floor = inverse_floor(ip + b * D, D);
          T* gc = gcp + b * D * h * w;
          for (int64_t V = i * factor; V < (i + 1) * factor; ++V) {
            const Tap<T> ty = upsample_tap<T>(V, factor, h);
            planes.statistics(ty, l.data(), m.data(), s.data(), E.data());
            const T* g = gp + (b * H + V) * W;
            for (int64_t U = 0; U < W; ++U) {
              // s becomes a = dL/dE / s.
              s[U] = E[U] > floor ? -g[U] / (E[U] * E[U] * s[U]) : T(0);
            }
            for (int64_t k = 0; k < D; ++k) {
              planes.row(k, ty, l.data());
              T* r0 = gc + (k * h + ty.i0) * w;
              T* r1 = gc + (k * h + ty.i1) * w;
              for (int64_t U = 0; U < W; ++U) {
                const T gl = s[U] * std::exp(l[U] - m[U]) * (ip[b * D + k] - E[U]);
                const Tap<T>& tx = taps_u[U];
                const T top = gl * (1 - ty.t), bottom = gl * ty.t;
                r0[tx.i0] += top * (1 - tx.t);
                r0[tx.i1] += top * tx.t;
                r1[tx.i0] += bottom * (1 - tx.t);
                r1[tx.i1] += bottom * tx.t;
              }
            }
          }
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

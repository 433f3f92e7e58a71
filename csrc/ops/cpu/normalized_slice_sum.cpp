// CPU kernels of nassd::normalized_slice_sum, y = s / max(|s|, eps) with s = sum_S x (the last step
// of NNet, DESIGN §3.2), and of its backward op. One pass per pixel over S and C: pixels are taken
// in tiles, and a tile's sums are accumulated with the pixel index innermost, so every read of x
// is contiguous and no (B,C,H,W) intermediate is written.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace nassd {
namespace {

constexpr int64_t kTile = 256;  // pixels per tile: C * kTile accumulators stay in L1

void check_x(const at::Tensor& x, double eps) {
  TORCH_CHECK(x.dim() == 5, "normalized_slice_sum: x must be (B,S,C,H,W), got ", x.sizes());
  TORCH_CHECK(at::isFloatingType(x.scalar_type()),
              "normalized_slice_sum: x must be floating point, got ", x.scalar_type());
  TORCH_CHECK(std::isfinite(eps) && eps >= 0,
              "normalized_slice_sum: eps must be finite and >= 0, got ", eps);
}

// s[c * kTile + i] = sum_k x[k, c, p0 + i] for i < n, where x points at one sample (S,C,H*W).
template <typename scalar_t, typename opmath_t>
void slice_sum_tile(const scalar_t* x, int64_t S, int64_t C, int64_t HW, int64_t p0, int64_t n,
                    opmath_t* s) {
  std::fill(s, s + C * kTile, opmath_t(0));
  for (int64_t k = 0; k < S; ++k) {
    for (int64_t c = 0; c < C; ++c) {
      const scalar_t* src = x + (k * C + c) * HW + p0;
      opmath_t* dst = s + c * kTile;
      for (int64_t i = 0; i < n; ++i) dst[i] += static_cast<opmath_t>(src[i]);
    }
  }
}

// norm[i] = |s_i| over the C channels of the tile.
template <typename opmath_t>
void channel_norm_tile(const opmath_t* s, int64_t C, int64_t n, opmath_t* norm) {
  std::fill(norm, norm + n, opmath_t(0));
  for (int64_t c = 0; c < C; ++c)
    for (int64_t i = 0; i < n; ++i) norm[i] += s[c * kTile + i] * s[c * kTile + i];
  for (int64_t i = 0; i < n; ++i) norm[i] = std::sqrt(norm[i]);
}

at::Tensor normalized_slice_sum_cpu(const at::Tensor& x_in, double eps) {
  check_x(x_in, eps);
  const at::Tensor x = x_in.contiguous();
  const int64_t B = x.size(0), S = x.size(1), C = x.size(2), HW = x.size(3) * x.size(4);
  at::Tensor y = at::empty({B, C, x.size(3), x.size(4)}, x.options());
  if (y.numel() == 0) return y;
  const int64_t tiles = (HW + kTile - 1) / kTile;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "normalized_slice_sum_cpu", [&] {
    using opmath_t = at::opmath_type<scalar_t>;
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    scalar_t* yp = y.mutable_data_ptr<scalar_t>();
    const opmath_t eps_t = static_cast<opmath_t>(eps);
    at::parallel_for(0, B * tiles, 1, [&](int64_t begin, int64_t end) {
      std::vector<opmath_t> s(C * kTile), norm(kTile);
      for (int64_t t = begin; t < end; ++t) {
        const int64_t b = t / tiles, p0 = (t % tiles) * kTile, n = std::min(kTile, HW - p0);
        slice_sum_tile(xp + b * S * C * HW, S, C, HW, p0, n, s.data());
        channel_norm_tile(s.data(), C, n, norm.data());
        for (int64_t i = 0; i < n; ++i) norm[i] = std::max(norm[i], eps_t);
        for (int64_t c = 0; c < C; ++c) {
          scalar_t* dst = yp + (b * C + c) * HW + p0;
          for (int64_t i = 0; i < n; ++i) dst[i] = static_cast<scalar_t>(s[c * kTile + i] / norm[i]);
        }
      }
    });
  });
  return y;
}

// With n = |s| and y = s / n: where n >= eps (the clamp passes its gradient, as in autograd),
// d y / d s applied to g is (g - y (y . g)) / n; below eps the denominator is the constant eps and
// it is g / eps. The gradient of s is the same for every slice: written once, (B,1,C,H,W), and
// returned expanded over S.
at::Tensor normalized_slice_sum_backward_cpu(const at::Tensor& grad_in, const at::Tensor& x_in,
                                             double eps) {
  check_x(x_in, eps);
  const int64_t B = x_in.size(0), S = x_in.size(1), C = x_in.size(2), H = x_in.size(3),
                W = x_in.size(4), HW = H * W;
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == C &&
                  grad_in.size(2) == H && grad_in.size(3) == W,
              "_normalized_slice_sum_backward: grad must be (B,C,H,W) = (", B, ",", C, ",", H, ",",
              W, "), got ", grad_in.sizes());
  TORCH_CHECK(grad_in.device() == x_in.device(),
              "_normalized_slice_sum_backward: grad must be on the device of x, ", x_in.device());
  const at::Tensor x = x_in.contiguous();
  const at::Tensor grad = grad_in.to(x.scalar_type()).contiguous();
  at::Tensor grad_s = at::empty({B, 1, C, H, W}, x.options());
  if (grad_s.numel() == 0 || S == 0) return grad_s.expand({B, S, C, H, W});
  const int64_t tiles = (HW + kTile - 1) / kTile;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "normalized_slice_sum_backward_cpu", [&] {
    using opmath_t = at::opmath_type<scalar_t>;
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    const scalar_t* gp = grad.const_data_ptr<scalar_t>();
    scalar_t* gsp = grad_s.mutable_data_ptr<scalar_t>();
    const opmath_t eps_t = static_cast<opmath_t>(eps);
    at::parallel_for(0, B * tiles, 1, [&](int64_t begin, int64_t end) {
      std::vector<opmath_t> s(C * kTile), norm(kTile), y_dot_g(kTile);
      for (int64_t t = begin; t < end; ++t) {
        const int64_t b = t / tiles, p0 = (t % tiles) * kTile, n = std::min(kTile, HW - p0);
        slice_sum_tile(xp + b * S * C * HW, S, C, HW, p0, n, s.data());
        channel_norm_tile(s.data(), C, n, norm.data());
        const scalar_t* g = gp + b * C * HW + p0;
        // s becomes y where the norm is at least eps; y_dot_g = y . g there, 0 elsewhere.
        std::fill(y_dot_g.begin(), y_dot_g.end(), opmath_t(0));
        for (int64_t c = 0; c < C; ++c) {
          for (int64_t i = 0; i < n; ++i) {
            opmath_t& si = s[c * kTile + i];
            const bool above = norm[i] >= eps_t && norm[i] > 0;
            si = above ? si / norm[i] : opmath_t(0);
            y_dot_g[i] += si * static_cast<opmath_t>(g[c * HW + i]);
          }
        }
        for (int64_t i = 0; i < n; ++i) norm[i] = std::max(norm[i], eps_t);
        for (int64_t c = 0; c < C; ++c) {
          scalar_t* dst = gsp + (b * C + c) * HW + p0;
          for (int64_t i = 0; i < n; ++i) {
            const opmath_t si = s[c * kTile + i];
            dst[i] = static_cast<scalar_t>((static_cast<opmath_t>(g[c * HW + i]) - si * y_dot_g[i]) / norm[i]);
          }
        }
      }
    });
  });
  return grad_s.expand({B, S, C, H, W});
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CPU, m) {
  m.impl("normalized_slice_sum", &nassd::normalized_slice_sum_cpu);
  m.impl("_normalized_slice_sum_backward", &nassd::normalized_slice_sum_backward_cpu);
}

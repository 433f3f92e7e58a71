// CPU kernels of nassd::depth_normal_consistency, the paper's L_c (eq. 3-4, DESIGN §3.3), and of
// its backward op. The forward is one pass over the rows; the reductions are per-row partial sums
// added up serially afterwards, so the result does not depend on the number of threads, and the
// count of valid (pixel, component) pairs comes out with the loss (saved for backward). The
// backward is a gather: pass 1 writes the loss derivative of every (pixel, component) into a
// zero-bordered buffer, pass 2 reads the 3x3 neighbourhood of each pixel from it. No atomics.
#include "ops/depth_normal_consistency.h"

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <tuple>
#include <vector>

namespace nassd {
namespace {

void check_parameters(double beta, double scale, double eps) {
  TORCH_CHECK(std::isfinite(beta) && beta >= 0,
              "depth_normal_consistency: beta must be finite and >= 0, got ", beta);
  TORCH_CHECK(std::isfinite(scale), "depth_normal_consistency: scale must be finite, got ", scale);
  TORCH_CHECK(std::isfinite(eps) && eps >= 0,
              "depth_normal_consistency: eps must be finite and >= 0, got ", eps);
}

// Smooth L1 (as torch.nn.functional.smooth_l1_loss; beta = 0 is L1) and its derivative.
template <typename T>
inline T huber(T x, T beta) {
  const T z = std::abs(x);
  return z < beta ? T(0.5) * z * z / beta : z - T(0.5) * beta;
}

template <typename T>
inline T huber_derivative(T x, T beta) {
  if (x > beta) return T(1);
  if (x < -beta) return T(-1);
  return beta > 0 ? x / beta : T(0);
}

// One sample of the loss: its tensors (contiguous, opmath on read) and its camera.
template <typename scalar_t, typename T>
struct Sample {
  const scalar_t* Z;  // (H,W)
  const scalar_t* n;  // (3,H,W)
  const bool* mask;   // (H,W), or nullptr
  int64_t H, W;
  T fx, fy, cx, cy, eps, scale;

  T depth(int64_t v, int64_t u) const { return static_cast<T>(Z[v * W + u]); }
  T normal(int64_t c, int64_t v, int64_t u) const {
    return static_cast<T>(n[(c * H + v) * W + u]);
  }

  // The 3x3 neighbourhood of (v,u) lies inside the image and inside the mask.
  bool inside(int64_t v, int64_t u) const {
    if (v < 1 || u < 1 || v + 1 >= H || u + 1 >= W) return false;
    if (mask == nullptr) return true;
    for (int64_t i = v - 1; i <= v + 1; ++i) {
      const bool* row = mask + i * W + u - 1;
      if (!(row[0] && row[1] && row[2])) return false;
    }
    return true;
  }

  // r = (rx, ry, 1) = K^-1 (u, v, 1) and d = n.r at (v,u).
  void ray(int64_t v, int64_t u, T nx, T ny, T nz, T& rx, T& ry, T& d) const {
    rx = (static_cast<T>(u) - cx) / fx;
    ry = (static_cast<T>(v) - cy) / fy;
    d = nx * rx + ny * ry + nz;
  }

  // ray(), and false where the surface is seen edge-on (|n.r| < eps |n| |r|) or n.r = 0 (n = 0
  // among them).
  bool facing(int64_t v, int64_t u, T nx, T ny, T nz, T& rx, T& ry, T& d) const {
    ray(v, u, nx, ny, nz, rx, ry, d);
    const T n_len = std::sqrt(nx * nx + ny * ny + nz * nz);
    const T r_len = std::sqrt(rx * rx + ry * ry + T(1));
    return std::abs(d) >= eps * n_len * r_len && d != T(0);
  }

  // Whether (v,u) counts, and there scale * (estimate 1 - estimate 2) of dZ/du and dZ/dv.
  bool difference(int64_t v, int64_t u, T& diff_u, T& diff_v) const {
    if (!inside(v, u)) return false;
    const T nx = normal(0, v, u), ny = normal(1, v, u), nz = normal(2, v, u);
    T rx, ry, d;
    if (!facing(v, u, nx, ny, nz, rx, ry, d)) return false;
    // Estimate 1: Sobel [[-1,0,1],[-2,0,2],[-1,0,1]]/8 and its transpose, as cross-correlation.
    const T sobel_u = ((depth(v - 1, u + 1) - depth(v - 1, u - 1)) +
                       T(2) * (depth(v, u + 1) - depth(v, u - 1)) +
                       (depth(v + 1, u + 1) - depth(v + 1, u - 1))) * T(0.125);
    const T sobel_v = ((depth(v + 1, u - 1) - depth(v - 1, u - 1)) +
                       T(2) * (depth(v + 1, u) - depth(v - 1, u)) +
                       (depth(v + 1, u + 1) - depth(v - 1, u + 1))) * T(0.125);
    // Estimate 2, paper eq. 3-4: dZ/du = -n_x Z / (f_x n.r), dZ/dv = -n_y Z / (f_y n.r).
    const T Zp = depth(v, u);
    diff_u = scale * (sobel_u - (-nx * Zp) / (fx * d));
    diff_v = scale * (sobel_v - (-ny * Zp) / (fy * d));
    return true;
  }
};

// Tensors of one call, made contiguous, with the mask as bool and K in opmath.
struct Inputs {
  at::Tensor depth, normal, K, mask;
  int64_t B, H, W;
};

Inputs prepare(const at::Tensor& depth, const at::Tensor& normal, const at::Tensor& K,
               const c10::optional<at::Tensor>& mask) {
  check_consistency_inputs(depth, normal, K, mask);
  const auto opmath = depth.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  Inputs in;
  in.depth = depth.contiguous();
  in.normal = normal.contiguous();
  in.K = K.to(opmath).contiguous();
  // Any dtype: nonzero is valid; a bool mask is read as it is (no conversion pass).
  if (mask.has_value()) in.mask = (mask->scalar_type() == at::kBool ? *mask : mask->ne(0)).contiguous();
  in.B = depth.size(0);
  in.H = depth.size(2);
  in.W = depth.size(3);
  return in;
}

template <typename scalar_t, typename T>
Sample<scalar_t, T> sample(const Inputs& in, int64_t b, double scale, double eps) {
  const int64_t HW = in.H * in.W;
  const T* k = in.K.const_data_ptr<T>() + b * 9;
  return Sample<scalar_t, T>{in.depth.const_data_ptr<scalar_t>() + b * HW,
                             in.normal.const_data_ptr<scalar_t>() + b * 3 * HW,
                             in.mask.defined() ? in.mask.const_data_ptr<bool>() + b * HW : nullptr,
                             in.H, in.W, k[0], k[4], k[2], k[5], static_cast<T>(eps),
                             static_cast<T>(scale)};
}

int64_t row_grain(int64_t W) { return std::max<int64_t>(1, 8192 / std::max<int64_t>(W, 1)); }

// The loss and the number of valid (pixel, component) pairs (0 for reduction "none").
std::tuple<at::Tensor, at::Tensor> depth_normal_consistency_forward_cpu(
    const at::Tensor& depth_in, const at::Tensor& normal_in, const at::Tensor& K_in,
    const c10::optional<at::Tensor>& mask_in, double beta, double scale, double eps,
    c10::string_view reduction_in) {
  const int64_t reduction = consistency_reduction(reduction_in);
  check_parameters(beta, scale, eps);
  const Inputs in = prepare(depth_in, normal_in, K_in, mask_in);
  const int64_t B = in.B, H = in.H, W = in.W, rows = B * H;
  if (reduction == kReduceNone) {
    at::Tensor out = at::zeros({B, 2, H, W}, in.depth.options());
    const at::Tensor no_count = at::zeros({}, in.depth.options().dtype(at::kLong));
    if (out.numel() == 0) return {out, no_count};
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, in.depth.scalar_type(), "depth_normal_consistency_cpu", [&] {
      using T = at::opmath_type<scalar_t>;
      scalar_t* op = out.mutable_data_ptr<scalar_t>();
      const T beta_t = static_cast<T>(beta);
      at::parallel_for(0, rows, row_grain(W), [&](int64_t begin, int64_t end) {
        for (int64_t row = begin; row < end; ++row) {
          const int64_t b = row / H, v = row % H;
          const auto s = sample<scalar_t, T>(in, b, scale, eps);
          scalar_t* out_u = op + (b * 2 * H + v) * W;
          scalar_t* out_v = out_u + H * W;
          for (int64_t u = 0; u < W; ++u) {
            T du, dv;
            if (!s.difference(v, u, du, dv)) continue;
            out_u[u] = static_cast<scalar_t>(huber(du, beta_t));
            out_v[u] = static_cast<scalar_t>(huber(dv, beta_t));
          }
        }
      });
    });
    return {out, no_count};
  }
  std::vector<double> row_sum(rows, 0.0);
  std::vector<int64_t> row_count(rows, 0);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, in.depth.scalar_type(), "depth_normal_consistency_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const T beta_t = static_cast<T>(beta);
    at::parallel_for(0, rows, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H, v = row % H;
        const auto s = sample<scalar_t, T>(in, b, scale, eps);
        double sum = 0.0;
        int64_t count = 0;
        for (int64_t u = 0; u < W; ++u) {
          T du, dv;
          if (!s.difference(v, u, du, dv)) continue;
          sum += static_cast<double>(huber(du, beta_t)) + static_cast<double>(huber(dv, beta_t));
          count += 2;
        }
        row_sum[row] = sum;
        row_count[row] = count;
      }
    });
  });
  double total = 0.0;
  int64_t count = 0;
  for (int64_t row = 0; row < rows; ++row) {
    total += row_sum[row];
    count += row_count[row];
  }
  // "mean" averages over the valid (pixel, component) pairs; 0 when there are none.
  if (reduction == kReduceMean) total = count > 0 ? total / static_cast<double>(count) : 0.0;
  return {at::scalar_tensor(total, in.depth.options()),
          at::scalar_tensor(count, in.depth.options().dtype(at::kLong))};
}

at::Tensor depth_normal_consistency_cpu(const at::Tensor& depth, const at::Tensor& normal,
                                        const at::Tensor& K, const c10::optional<at::Tensor>& mask,
                                        double beta, double scale, double eps,
                                        c10::string_view reduction) {
  return std::get<0>(
      depth_normal_consistency_forward_cpu(depth, normal, K, mask, beta, scale, eps, reduction));
}

// Gradients, with res_c(q) = dL/d(scale * (est1_c - est2_c))(q) * scale (0 where q does not count):
//   grad_Z(p) = sum_c sum_{q in 3x3(p)} res_c(q) * (Sobel_c weight of Z(p) in est1_c(q))
//               - sum_c res_c(p) * d est2_c / dZ (p),
//   grad_n(p) = - sum_c res_c(p) * d est2_c / dn (p).
// `count` is the forward's number of valid pairs (the divisor of "mean").
std::tuple<at::Tensor, at::Tensor> depth_normal_consistency_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& depth_in, const at::Tensor& normal_in,
    const at::Tensor& K_in, const c10::optional<at::Tensor>& mask_in, const at::Tensor& count_in,
    double beta, double scale, double eps, c10::string_view reduction_in) {
  const int64_t reduction = consistency_reduction(reduction_in);
  check_parameters(beta, scale, eps);
  const Inputs in = prepare(depth_in, normal_in, K_in, mask_in);
  const int64_t B = in.B, H = in.H, W = in.W, rows = B * H;
  TORCH_CHECK(grad_in.device() == in.depth.device(),
              "_depth_normal_consistency_backward: grad must be on the device of depth");
  if (reduction == kReduceNone) {
    TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == 2 &&
                    grad_in.size(2) == H && grad_in.size(3) == W,
                "_depth_normal_consistency_backward: grad must be (B,2,H,W) = (", B, ",2,", H, ",",
                W, ") for reduction 'none', got ", grad_in.sizes());
  } else {
    TORCH_CHECK(grad_in.numel() == 1,
                "_depth_normal_consistency_backward: grad must be a scalar for reduction '",
                std::string(reduction_in), "', got ", grad_in.sizes());
  }
  TORCH_CHECK(count_in.numel() == 1 && !at::isFloatingType(count_in.scalar_type()),
              "_depth_normal_consistency_backward: count must be the forward's integer count of "
              "valid pairs, got ", count_in.scalar_type(), " of shape ", count_in.sizes());
  at::Tensor grad_depth = at::empty_like(in.depth);
  at::Tensor grad_normal = at::empty_like(in.normal);
  if (grad_depth.numel() == 0) return {grad_depth, grad_normal};
  const at::Tensor grad_map =
      reduction == kReduceNone ? grad_in.to(in.depth.scalar_type()).contiguous() : at::Tensor();
  const double grad_scalar = reduction == kReduceNone ? 1.0 : grad_in.item<double>();
  // res with a zero border of one pixel: (B,2,H+2,W+2), so pass 2 reads it without bounds checks.
  const int64_t Hp = H + 2, Wp = W + 2;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, in.depth.scalar_type(), "depth_normal_consistency_backward_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const T beta_t = static_cast<T>(beta), scale_t = static_cast<T>(scale);
    std::vector<T> res(B * 2 * Hp * Wp, T(0));
    const scalar_t* gmap = grad_map.defined() ? grad_map.const_data_ptr<scalar_t>() : nullptr;
    // Pass 1: res_c(q) without the factor of "sum"/"mean".
    at::parallel_for(0, rows, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H, v = row % H;
        const auto s = sample<scalar_t, T>(in, b, scale, eps);
        T* res_u = res.data() + (b * 2 * Hp + v + 1) * Wp + 1;
        T* res_v = res_u + Hp * Wp;
        const scalar_t* g_u = gmap != nullptr ? gmap + (b * 2 * H + v) * W : nullptr;
        const scalar_t* g_v = gmap != nullptr ? g_u + H * W : nullptr;
        for (int64_t u = 0; u < W; ++u) {
          T du, dv;
          if (!s.difference(v, u, du, dv)) continue;
          res_u[u] = scale_t * huber_derivative(du, beta_t);
          res_v[u] = scale_t * huber_derivative(dv, beta_t);
          if (g_u != nullptr) {
            res_u[u] *= static_cast<T>(g_u[u]);
            res_v[u] *= static_cast<T>(g_v[u]);
          }
        }
      }
    });
    double factor = grad_scalar;
    if (reduction == kReduceMean) {
      const int64_t count = count_in.item<int64_t>();
      factor = count > 0 ? grad_scalar / static_cast<double>(count) : 0.0;
    }
    const T factor_t = static_cast<T>(factor);
    scalar_t* gzp = grad_depth.mutable_data_ptr<scalar_t>();
    scalar_t* gnp = grad_normal.mutable_data_ptr<scalar_t>();
    // Pass 2: gather.
    at::parallel_for(0, rows, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H, v = row % H;
        const auto s = sample<scalar_t, T>(in, b, scale, eps);
        // Image rows v-1, v, v+1 of res_u and res_v (padded rows v, v+1, v+2); columns u-1, u,
        // u+1 of the image are [u], [u+1], [u+2] of these.
        const T* ru0 = res.data() + (b * 2 * Hp + v) * Wp;
        const T* ru1 = ru0 + Wp;
        const T* ru2 = ru0 + 2 * Wp;
        const T* rv0 = ru0 + Hp * Wp;
        const T* rv1 = rv0 + Wp;
        const T* rv2 = rv0 + 2 * Wp;
        scalar_t* gz = gzp + (b * H + v) * W;
        scalar_t* gnx = gnp + (b * 3 * H + v) * W;
        scalar_t* gny = gnx + H * W;
        scalar_t* gnz = gny + H * W;
        for (int64_t u = 0; u < W; ++u) {
          // Transposed Sobel: Z(p) enters est1_u(p + (a,b)) with weight -b (2 if a = 0 else 1) / 8
          // and est1_v(p + (a,b)) with weight -a (2 if b = 0 else 1) / 8.
          T g = ((ru0[u] - ru0[u + 2]) + T(2) * (ru1[u] - ru1[u + 2]) + (ru2[u] - ru2[u + 2]) +
                 (rv0[u] - rv2[u]) + T(2) * (rv0[u + 1] - rv2[u + 1]) + (rv0[u + 2] - rv2[u + 2])) *
                T(0.125);
          const T res_u = ru1[u + 1], res_v = rv1[u + 1];
          if (res_u != T(0) || res_v != T(0)) {
            // Nonzero only where the pixel counts, so n.r != 0 here.
            const T nx = s.normal(0, v, u), ny = s.normal(1, v, u), nz = s.normal(2, v, u);
            const T Zp = s.depth(v, u);
            T rx, ry, d;
            s.ray(v, u, nx, ny, nz, rx, ry, d);
            // est2_u = -n_x Z / (f_x d), est2_v = -n_y Z / (f_y d), d = n.r:
            //   d est2_u/dZ = -n_x / (f_x d),  d est2_u/dn = -Z/(f_x d) e_x + n_x Z / (f_x d^2) r.
            const T wu = res_u / (s.fx * d), wv = res_v / (s.fy * d);
            const T a = wu * nx + wv * ny;  // -sum_c res_c d est2_c/dZ
            g += a;
            const T az = a * Zp / d;
            gnx[u] = static_cast<scalar_t>(factor_t * (wu * Zp - az * rx));
            gny[u] = static_cast<scalar_t>(factor_t * (wv * Zp - az * ry));
            gnz[u] = static_cast<scalar_t>(factor_t * (-az));
          } else {
            gnx[u] = gny[u] = gnz[u] = scalar_t(0);
          }
          gz[u] = static_cast<scalar_t>(factor_t * g);
        }
      }
    });
  });
  return {grad_depth, grad_normal};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CPU, m) {
  m.impl("depth_normal_consistency", &nassd::depth_normal_consistency_cpu);
  m.impl("_depth_normal_consistency_forward", &nassd::depth_normal_consistency_forward_cpu);
  m.impl("_depth_normal_consistency_backward", &nassd::depth_normal_consistency_backward_cpu);
}

// CUDA kernels of nassd::depth_normal_consistency, the paper's consistency loss L_c (eq. 3-4,
// DESIGN §3.3), and of its backward op.
//
// Forward: one thread per pixel computes both components of the loss; "none" writes the (B,2,H,W)
// map, "mean" and "sum" reduce per block (sum and count of valid pixels) into per-block partials
// that one small kernel adds up in a fixed order (deterministic) and turns into the result on the
// device. Backward in gather form, no atomics: pass 1 (one thread per pixel) writes the upstream
// weight r_c = valid * g_c * scale * huber'(scale (est1_c - est2_c)) of both components and the
// pixel's own est2 term of grad_Z to a buffer, and grad_normal; pass 2 (one thread per pixel)
// gathers the Sobel terms of the 3x3 neighbours' r into grad_Z.
#include "ops/depth_normal_consistency.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <tuple>

#include "ops/cuda/launch.cuh"

namespace nassd {
namespace {

using cuda::blocks_for;
using cuda::global_thread;
using cuda::grid_stride;
using cuda::kThreads;

// Sobel filter of estimate 1 for dZ/du, [[-1,0,1],[-2,0,2],[-1,0,1]] / 8, applied as
// cross-correlation (as F.conv2d does): est1_u(v,u) = sum_ij sobel_u(i,j) Z(v+i-1, u+j-1); est1_v
// uses the transpose, sobel_u(j,i).
template <typename acc_t>
__device__ __forceinline__ constexpr acc_t sobel_u(int i, int j) {
  return static_cast<acc_t>((j - 1) * (i == 1 ? 2 : 1)) * acc_t(0.125);
}

struct Shape {
  int64_t B, H, W;
};

template <typename acc_t>
struct Params {
  acc_t beta, scale, eps;
};

// What the loss needs at one pixel. Only `valid` is set for a pixel that is not valid.
template <typename acc_t>
struct Pixel {
  bool valid;
  acc_t Z, nx, ny, nz, rx, ry, d, fx, fy;
  acc_t diff[2];  // scale * (est1_c - est2_c)
};

// The pixel counts when its whole 3x3 neighbourhood is inside the image and the mask (nullptr: no
// mask), and the surface is not seen edge-on: |n.r| >= eps |n| |r| and n.r != 0 (n = 0 is out).
template <typename scalar_t, typename acc_t>
__device__ __forceinline__ Pixel<acc_t> pixel_terms(const scalar_t* __restrict__ depth,
                                                    const scalar_t* __restrict__ normal,
                                                    const acc_t* __restrict__ K,
                                                    const bool* __restrict__ mask, int64_t b,
                                                    int64_t v, int64_t u, const Shape& s,
                                                    const Params<acc_t>& prm) {
  Pixel<acc_t> px;
  px.valid = false;
  if (v < 1 || v > s.H - 2 || u < 1 || u > s.W - 2) return px;
  const int64_t HW = s.H * s.W, p = v * s.W + u;
  if (mask != nullptr) {
    const bool* m = mask + b * HW + p;
#pragma unroll
    for (int i = -1; i <= 1; ++i) {
#pragma unroll
      for (int j = -1; j <= 1; ++j) {
        if (!m[i * s.W + j]) return px;
      }
    }
  }
  const acc_t* Kb = K + 9 * b;
  px.fx = Kb[0];
  px.fy = Kb[4];
  const acc_t cx = Kb[2], cy = Kb[5];
  const scalar_t* n = normal + b * 3 * HW + p;
  px.nx = static_cast<acc_t>(n[0]);
  px.ny = static_cast<acc_t>(n[HW]);
  px.nz = static_cast<acc_t>(n[2 * HW]);
  px.rx = (static_cast<acc_t>(u) - cx) / px.fx;  // r = ((u-cx)/fx, (v-cy)/fy, 1)
  px.ry = (static_cast<acc_t>(v) - cy) / px.fy;
  px.d = px.nx * px.rx + px.ny * px.ry + px.nz;
  const acc_t n_len = ::sqrt(px.nx * px.nx + px.ny * px.ny + px.nz * px.nz);
  const acc_t r_len = ::sqrt(px.rx * px.rx + px.ry * px.ry + acc_t(1));
  if (!(::fabs(px.d) >= prm.eps * n_len * r_len) || px.d == acc_t(0)) return px;
  px.valid = true;

  const scalar_t* z = depth + b * HW + p;
  px.Z = static_cast<acc_t>(z[0]);
  acc_t est1_u = acc_t(0), est1_v = acc_t(0);
#pragma unroll
  for (int i = 0; i < 3; ++i) {
#pragma unroll
    for (int j = 0; j < 3; ++j) {
      const acc_t zij = static_cast<acc_t>(z[(i - 1) * s.W + (j - 1)]);
      est1_u += sobel_u<acc_t>(i, j) * zij;
      est1_v += sobel_u<acc_t>(j, i) * zij;
    }
  }
  // Estimate 2 (eq. 3-4): dZ/du = -n_x Z / (f_x n.r), dZ/dv = -n_y Z / (f_y n.r).
  const acc_t est2_u = -px.nx * px.Z / (px.fx * px.d);
  const acc_t est2_v = -px.ny * px.Z / (px.fy * px.d);
  px.diff[0] = prm.scale * (est1_u - est2_u);
  px.diff[1] = prm.scale * (est1_v - est2_v);
  return px;
}

// Smooth L1 (Huber) of x with threshold beta, as F.smooth_l1_loss; beta = 0 is the L1 loss.
template <typename acc_t>
__device__ __forceinline__ acc_t huber(acc_t x, acc_t beta) {
  const acc_t a = ::fabs(x);
  return a < beta ? acc_t(0.5) * x * x / beta : a - acc_t(0.5) * beta;
}

template <typename acc_t>
__device__ __forceinline__ acc_t huber_derivative(acc_t x, acc_t beta) {
  if (::fabs(x) < beta) return x / beta;
  return x > acc_t(0) ? acc_t(1) : x < acc_t(0) ? acc_t(-1) : acc_t(0);
}

// Sum of a and n over the block (blockDim.x = kThreads); the totals are valid in thread 0.
template <typename acc_t>
__device__ __forceinline__ void block_sum(acc_t& a, int64_t& n) {
  constexpr unsigned kFull = 0xffffffffu;
  __shared__ acc_t warp_a[kThreads / 32];
  __shared__ int64_t warp_n[kThreads / 32];
#pragma unroll
  for (int offset = 16; offset > 0; offset /= 2) {
    a += __shfl_down_sync(kFull, a, offset);
    n += __shfl_down_sync(kFull, n, offset);
  }
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  if (lane == 0) {
    warp_a[warp] = a;
    warp_n[warp] = n;
  }
  __syncthreads();
  if (warp == 0) {
    a = lane < kThreads / 32 ? warp_a[lane] : acc_t(0);
    n = lane < kThreads / 32 ? warp_n[lane] : 0;
#pragma unroll
    for (int offset = 16; offset > 0; offset /= 2) {
      a += __shfl_down_sync(kFull, a, offset);
      n += __shfl_down_sync(kFull, n, offset);
    }
  }
}

// kMap: write the (B,2,H,W) loss map (zeros where not valid); otherwise write this block's sum of
// the loss and count of valid pixels to partial_sum/partial_count[blockIdx.x].
template <typename scalar_t, typename acc_t, bool kMap>
__global__ void __launch_bounds__(kThreads)
    consistency_forward_kernel(const scalar_t* __restrict__ depth, const scalar_t* __restrict__ normal,
                               const acc_t* __restrict__ K, const bool* __restrict__ mask,
                               scalar_t* __restrict__ loss_map, acc_t* __restrict__ partial_sum,
                               int64_t* __restrict__ partial_count, Shape s, Params<acc_t> prm) {
  const int64_t HW = s.H * s.W, n = s.B * HW;
  acc_t sum = acc_t(0);
  int64_t count = 0;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t b = i / HW, p = i % HW;
    const Pixel<acc_t> px = pixel_terms(depth, normal, K, mask, b, p / s.W, p % s.W, s, prm);
    const acc_t lu = px.valid ? huber(px.diff[0], prm.beta) : acc_t(0);
    const acc_t lv = px.valid ? huber(px.diff[1], prm.beta) : acc_t(0);
    if (kMap) {
      loss_map[(b * 2) * HW + p] = static_cast<scalar_t>(lu);
      loss_map[(b * 2 + 1) * HW + p] = static_cast<scalar_t>(lv);
    } else {
      sum += lu + lv;
      count += px.valid;
    }
  }
  if (!kMap) {
    block_sum(sum, count);
    if (threadIdx.x == 0) {
      partial_sum[blockIdx.x] = sum;
      partial_count[blockIdx.x] = count;
    }
  }
}

// One block: adds the partials in a fixed order, stores (sum, count of valid pixels) in stats and,
// when result is not null, the reduced loss: sum, or for the mean sum / (2 count) (0 when none).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    consistency_total_kernel(const acc_t* __restrict__ partial_sum,
                             const int64_t* __restrict__ partial_count, int64_t partials,
                             acc_t* __restrict__ stats, scalar_t* __restrict__ result, bool mean) {
  acc_t sum = acc_t(0);
  int64_t count = 0;
  for (int64_t i = threadIdx.x; i < partials; i += blockDim.x) {
    sum += partial_sum[i];
    count += partial_count[i];
  }
  block_sum(sum, count);
  if (threadIdx.x == 0) {
    stats[0] = sum;
    stats[1] = static_cast<acc_t>(count);
    if (result != nullptr) {
      // Every valid pixel has two (pixel, component) pairs.
      const acc_t pairs = count > 0 ? static_cast<acc_t>(2 * count) : acc_t(1);
      result[0] = static_cast<scalar_t>(mean ? sum / pairs : sum);
    }
  }
}

// Backward pass 1. grad is the (B,2,H,W) map (kMap) or the scalar upstream gradient, divided by the
// number of valid pairs for the mean (stats[1] holds the valid pixels). Writes r_u, r_v and the
// pixel's own est2 term of grad_Z, -sum_c r_c d(est2_c)/dZ, to work (B,3,H,W), and
// grad_normal = -sum_c r_c d(est2_c)/dn.
template <typename scalar_t, typename acc_t, bool kMap>
__global__ void __launch_bounds__(kThreads)
    consistency_backward_local_kernel(const scalar_t* __restrict__ grad,
                                      const acc_t* __restrict__ stats, bool mean,
                                      const scalar_t* __restrict__ depth,
                                      const scalar_t* __restrict__ normal,
                                      const acc_t* __restrict__ K, const bool* __restrict__ mask,
                                      acc_t* __restrict__ work, scalar_t* __restrict__ grad_normal,
                                      Shape s, Params<acc_t> prm) {
  const int64_t HW = s.H * s.W, n = s.B * HW;
  acc_t g_scalar = acc_t(0);
  if (!kMap) {
    g_scalar = static_cast<acc_t>(grad[0]);
    if (mean) g_scalar /= stats[1] > acc_t(0) ? acc_t(2) * stats[1] : acc_t(1);
  }
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t b = i / HW, p = i % HW;
    const Pixel<acc_t> px = pixel_terms(depth, normal, K, mask, b, p / s.W, p % s.W, s, prm);
    acc_t r_u = acc_t(0), r_v = acc_t(0), local_z = acc_t(0);
    acc_t gn_x = acc_t(0), gn_y = acc_t(0), gn_z = acc_t(0);
    if (px.valid) {
      const acc_t g_u = kMap ? static_cast<acc_t>(grad[(b * 2) * HW + p]) : g_scalar;
      const acc_t g_v = kMap ? static_cast<acc_t>(grad[(b * 2 + 1) * HW + p]) : g_scalar;
      r_u = g_u * prm.scale * huber_derivative(px.diff[0], prm.beta);
      r_v = g_v * prm.scale * huber_derivative(px.diff[1], prm.beta);
      // est2_u = -n_x Z / (f_x d), est2_v = -n_y Z / (f_y d), d = n.r; the loss has -est2_c.
      const acc_t d2 = px.d * px.d;
      local_z = r_u * px.nx / (px.fx * px.d) + r_v * px.ny / (px.fy * px.d);
      // d est2_u / dn = (-Z/(fx d) + n_x Z r_x/(fx d^2), n_x Z r_y/(fx d^2), n_x Z/(fx d^2)).
      const acc_t au = px.nx * px.Z / (px.fx * d2), av = px.ny * px.Z / (px.fy * d2);
      gn_x = -(r_u * (-px.Z / (px.fx * px.d) + au * px.rx) + r_v * av * px.rx);
      gn_y = -(r_u * au * px.ry + r_v * (-px.Z / (px.fy * px.d) + av * px.ry));
      gn_z = -(r_u * au + r_v * av);
    }
    acc_t* w = work + b * 3 * HW + p;
    w[0] = r_u;
    w[HW] = r_v;
    w[2 * HW] = local_z;
    scalar_t* gn = grad_normal + b * 3 * HW + p;
    gn[0] = static_cast<scalar_t>(gn_x);
    gn[HW] = static_cast<scalar_t>(gn_y);
    gn[2 * HW] = static_cast<scalar_t>(gn_z);
  }
}

// Backward pass 2: grad_Z(p) = local(p) + sum_c sum_{q in 3x3 around p} r_c(q) S_c[p - q], the
// transpose of the Sobel cross-correlation (neighbours outside the image contribute nothing).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    consistency_backward_depth_kernel(const acc_t* __restrict__ work,
                                      scalar_t* __restrict__ grad_depth, Shape s) {
  const int64_t HW = s.H * s.W, n = s.B * HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t b = i / HW, p = i % HW, v = p / s.W, u = p % s.W;
    const acc_t* w = work + b * 3 * HW;
    acc_t g = w[2 * HW + p];
#pragma unroll
    for (int i2 = 0; i2 < 3; ++i2) {
#pragma unroll
      for (int j = 0; j < 3; ++j) {
        // est1_c(q) reads Z(q_v + i2 - 1, q_u + j - 1): p is that tap for q = p - (i2-1, j-1).
        const int64_t qv = v - (i2 - 1), qu = u - (j - 1);
        if (qv < 0 || qv >= s.H || qu < 0 || qu >= s.W) continue;
        const int64_t q = qv * s.W + qu;
        g += sobel_u<acc_t>(i2, j) * w[q] + sobel_u<acc_t>(j, i2) * w[HW + q];
      }
    }
    grad_depth[i] = static_cast<scalar_t>(g);
  }
}

struct Prepared {
  at::Tensor depth, normal, K, mask;  // mask: bool (B,1,H,W) or undefined
  Shape shape;
  int64_t reduction;
};

Prepared prepare(const at::Tensor& depth, const at::Tensor& normal, const at::Tensor& K,
                 const c10::optional<at::Tensor>& mask, c10::string_view reduction) {
  Prepared p;
  p.reduction = consistency_reduction(reduction);
  check_consistency_inputs(depth, normal, K, mask);
  TORCH_CHECK(depth.is_cuda(), "depth_normal_consistency: the CUDA kernel got tensors on ",
              depth.device());
  const auto acc_type = at::toOpMathType(depth.scalar_type());
  p.depth = depth.contiguous();
  p.normal = normal.contiguous();
  p.K = K.to(acc_type).contiguous();
  if (mask.has_value()) p.mask = mask->ne(0).contiguous();  // any dtype: nonzero is valid
  p.shape = Shape{depth.size(0), depth.size(2), depth.size(3)};
  return p;
}

template <typename acc_t>
Params<acc_t> params_of(double beta, double scale, double eps) {
  TORCH_CHECK(beta >= 0, "depth_normal_consistency: beta must be >= 0, got ", beta);
  return Params<acc_t>{static_cast<acc_t>(beta), static_cast<acc_t>(scale), static_cast<acc_t>(eps)};
}

const bool* mask_ptr(const Prepared& p) {
  return p.mask.defined() ? p.mask.const_data_ptr<bool>() : nullptr;
}

// Sum of the loss and count of valid pixels into stats (2 elements, opmath) and, when result is
// defined, the reduced loss into result; all on the device.
template <typename scalar_t, typename acc_t>
void reduce_loss(const Prepared& p, const Params<acc_t>& prm, at::Tensor& stats, at::Tensor* result) {
  const Shape& s = p.shape;
  const unsigned int blocks = blocks_for(s.B * s.H * s.W);
  auto partial_sum = at::empty({blocks}, stats.options());
  auto partial_count = at::empty({blocks}, stats.options().dtype(at::kLong));
  auto stream = c10::cuda::getCurrentCUDAStream();
  consistency_forward_kernel<scalar_t, acc_t, false><<<blocks, kThreads, 0, stream>>>(
      p.depth.const_data_ptr<scalar_t>(), p.normal.const_data_ptr<scalar_t>(),
      p.K.const_data_ptr<acc_t>(), mask_ptr(p), nullptr, partial_sum.mutable_data_ptr<acc_t>(),
      partial_count.mutable_data_ptr<int64_t>(), s, prm);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  consistency_total_kernel<scalar_t, acc_t><<<1, kThreads, 0, stream>>>(
      partial_sum.const_data_ptr<acc_t>(),
      partial_count.const_data_ptr<int64_t>(), blocks,
      stats.mutable_data_ptr<acc_t>(), result ? result->mutable_data_ptr<scalar_t>() : nullptr,
      p.reduction == kReduceMean);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

at::Tensor depth_normal_consistency_cuda(const at::Tensor& depth, const at::Tensor& normal,
                                         const at::Tensor& K, const c10::optional<at::Tensor>& mask,
                                         double beta, double scale, double eps,
                                         c10::string_view reduction) {
  c10::cuda::CUDAGuard device_guard(depth.device());
  const Prepared p = prepare(depth, normal, K, mask, reduction);
  const Shape& s = p.shape;
  const int64_t pixels = s.B * s.H * s.W;
  if (p.reduction == kReduceNone) {
    auto loss_map = at::empty({s.B, 2, s.H, s.W}, p.depth.options());
    if (pixels == 0) return loss_map;
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::ScalarType::Half, at::ScalarType::BFloat16, p.depth.scalar_type(),
        "depth_normal_consistency_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          consistency_forward_kernel<scalar_t, acc_t, true>
              <<<blocks_for(pixels), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
                  p.depth.const_data_ptr<scalar_t>(), p.normal.const_data_ptr<scalar_t>(),
                  p.K.const_data_ptr<acc_t>(), mask_ptr(p), loss_map.mutable_data_ptr<scalar_t>(),
                  nullptr, nullptr, s, params_of<acc_t>(beta, scale, eps));
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
    return loss_map;
  }
  if (pixels == 0) return at::zeros({}, p.depth.options());
  auto result = at::empty({}, p.depth.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.depth.scalar_type(),
      "depth_normal_consistency_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        auto stats = at::empty({2}, p.depth.options().dtype(at::toOpMathType(p.depth.scalar_type())));
        reduce_loss<scalar_t, acc_t>(p, params_of<acc_t>(beta, scale, eps), stats, &result);
      });
  return result;
}

std::tuple<at::Tensor, at::Tensor> depth_normal_consistency_backward_cuda(
    const at::Tensor& grad_in, const at::Tensor& depth, const at::Tensor& normal,
    const at::Tensor& K, const c10::optional<at::Tensor>& mask, double beta, double scale,
    double eps, c10::string_view reduction) {
  c10::cuda::CUDAGuard device_guard(depth.device());
  const Prepared p = prepare(depth, normal, K, mask, reduction);
  const Shape& s = p.shape;
  const bool map = p.reduction == kReduceNone;
  if (map) {
    TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == s.B && grad_in.size(1) == 2 &&
                    grad_in.size(2) == s.H && grad_in.size(3) == s.W,
                "depth_normal_consistency backward: grad must be (B,2,H,W) = (", s.B, ",2,", s.H,
                ",", s.W, ") for reduction 'none', got ", grad_in.sizes());
  } else {
    TORCH_CHECK(grad_in.numel() == 1, "depth_normal_consistency backward: grad must be a scalar for "
                "reduction '", std::string(reduction), "', got shape ", grad_in.sizes());
  }
  TORCH_CHECK(grad_in.scalar_type() == depth.scalar_type(),
              "depth_normal_consistency backward: grad dtype ", grad_in.scalar_type(),
              " differs from depth dtype ", depth.scalar_type());
  TORCH_CHECK(grad_in.device() == depth.device(), "depth_normal_consistency backward: grad is on ",
              grad_in.device(), " but depth is on ", depth.device());
  const auto grad = grad_in.contiguous();
  auto grad_depth = at::empty_like(p.depth);
  auto grad_normal = at::empty_like(p.normal);
  const int64_t pixels = s.B * s.H * s.W;
  if (pixels == 0) return {grad_depth, grad_normal};

  const auto acc_type = at::toOpMathType(depth.scalar_type());
  auto work = at::empty({s.B, 3, s.H, s.W}, p.depth.options().dtype(acc_type));
  auto stats = at::empty({2}, p.depth.options().dtype(acc_type));
  const unsigned int blocks = blocks_for(pixels);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.depth.scalar_type(),
      "depth_normal_consistency_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        const auto prm = params_of<acc_t>(beta, scale, eps);
        const bool mean = p.reduction == kReduceMean;
        // The mean divides by the number of valid pairs: counted again here, on the device.
        if (mean) reduce_loss<scalar_t, acc_t>(p, prm, stats, nullptr);
        auto local = map ? consistency_backward_local_kernel<scalar_t, acc_t, true>
                         : consistency_backward_local_kernel<scalar_t, acc_t, false>;
        local<<<blocks, kThreads, 0, stream>>>(
            grad.const_data_ptr<scalar_t>(), stats.const_data_ptr<acc_t>(), mean,
            p.depth.const_data_ptr<scalar_t>(), p.normal.const_data_ptr<scalar_t>(),
            p.K.const_data_ptr<acc_t>(), mask_ptr(p), work.mutable_data_ptr<acc_t>(),
            grad_normal.mutable_data_ptr<scalar_t>(), s, prm);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
        consistency_backward_depth_kernel<scalar_t, acc_t><<<blocks, kThreads, 0, stream>>>(
            work.const_data_ptr<acc_t>(), grad_depth.mutable_data_ptr<scalar_t>(), s);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
  return {grad_depth, grad_normal};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CUDA, m) {
  m.impl("depth_normal_consistency", &nassd::depth_normal_consistency_cuda);
  m.impl("_depth_normal_consistency_backward", &nassd::depth_normal_consistency_backward_cuda);
}

// CUDA kernels of nassd::depth_normal_consistency, the paper's consistency loss L_c (eq. 3-4,
// DESIGN §3.3), and of its forward-with-count and backward ops.
//
// Forward: one thread per pixel computes both components of the loss; "none" writes the (B,2,H,W)
// map, "mean" and "sum" reduce per block (sum and count of valid pixels) into per-block partials
// that one small kernel adds up in a fixed order (deterministic) and turns into the result and the
// count of valid pairs on the device; the count is saved for the backward of "mean".
// Backward in gather form, one kernel, no atomics and no buffer in global memory: a block computes
// the upstream weights r_c = valid * g_c * scale * huber'(scale (est1_c - est2_c)) of a tile of
// pixels and its one-pixel halo into shared memory, then each thread gathers its 3x3 neighbours'
// r into grad_Z and writes grad_normal.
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

// One block: adds the partials in a fixed order and stores the number of valid (pixel, component)
// pairs, 2 per valid pixel, and the reduced loss: sum, or for the mean sum / pairs (0 when none).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    consistency_total_kernel(const acc_t* __restrict__ partial_sum,
                             const int64_t* __restrict__ partial_count, int64_t partials,
                             int64_t* __restrict__ pairs_out, scalar_t* __restrict__ result, bool mean) {
  acc_t sum = acc_t(0);
  int64_t count = 0;
  for (int64_t i = threadIdx.x; i < partials; i += blockDim.x) {
    sum += partial_sum[i];
    count += partial_count[i];
  }
  block_sum(sum, count);
  if (threadIdx.x == 0) {
    pairs_out[0] = 2 * count;
    const acc_t pairs = count > 0 ? static_cast<acc_t>(2 * count) : acc_t(1);
    result[0] = static_cast<scalar_t>(mean ? sum / pairs : sum);
  }
}

// The upstream weights r_c = g_c * scale * huber'(scale (est1_c - est2_c)) of a valid pixel;
// grad is the (B,2,H,W) map (kMap) or the scalar g_scalar.
template <typename scalar_t, typename acc_t, bool kMap>
__device__ __forceinline__ void residuals(const Pixel<acc_t>& px, const scalar_t* __restrict__ grad,
                                          acc_t g_scalar, int64_t b, int64_t p, int64_t HW,
                                          const Params<acc_t>& prm, acc_t& r_u, acc_t& r_v) {
  const acc_t g_u = kMap ? static_cast<acc_t>(grad[(b * 2) * HW + p]) : g_scalar;
  const acc_t g_v = kMap ? static_cast<acc_t>(grad[(b * 2 + 1) * HW + p]) : g_scalar;
  r_u = g_u * prm.scale * huber_derivative(px.diff[0], prm.beta);
  r_v = g_v * prm.scale * huber_derivative(px.diff[1], prm.beta);
}

// Output tile of the backward: kTileH x kTileW pixels, one per thread.
constexpr int kTileW = 32, kTileH = kThreads / kTileW;

// Backward, one block per tile of pixels (block-stride over the tiles, so every __syncthreads is
// reached by the whole block). The block first writes r_u, r_v of the tile and its one-pixel halo
// to shared memory (zero where not valid or outside the image), then each thread gathers
//   grad_Z(p) = -sum_c r_c(p) d(est2_c)/dZ + sum_c sum_{q in 3x3 around p} r_c(q) S_c[p - q]
// (the transpose of the Sobel cross-correlation) and writes grad_normal(p) = -sum_c r_c d(est2_c)/dn.
// For the mean, grad is divided by the forward's count of valid pairs.
template <typename scalar_t, typename acc_t, bool kMap>
__global__ void __launch_bounds__(kThreads)
    consistency_backward_kernel(const scalar_t* __restrict__ grad, const int64_t* __restrict__ pairs,
                                bool mean, const scalar_t* __restrict__ depth,
                                const scalar_t* __restrict__ normal, const acc_t* __restrict__ K,
                                const bool* __restrict__ mask, scalar_t* __restrict__ grad_depth,
                                scalar_t* __restrict__ grad_normal, Shape s, Params<acc_t> prm) {
  __shared__ acc_t r_tile[2][kTileH + 2][kTileW + 2];
  const int64_t HW = s.H * s.W;
  acc_t g_scalar = acc_t(0);
  if (!kMap) {
    g_scalar = static_cast<acc_t>(grad[0]);
    if (mean) g_scalar /= pairs[0] > 0 ? static_cast<acc_t>(pairs[0]) : acc_t(1);
  }
  const int64_t tiles_w = (s.W + kTileW - 1) / kTileW, tiles_h = (s.H + kTileH - 1) / kTileH;
  const int64_t tiles = s.B * tiles_h * tiles_w;
  for (int64_t tile = blockIdx.x; tile < tiles; tile += gridDim.x) {
    const int64_t b = tile / (tiles_h * tiles_w);
    const int64_t v_first = ((tile / tiles_w) % tiles_h) * kTileH;
    const int64_t u_first = (tile % tiles_w) * kTileW;
    for (int k = threadIdx.x; k < (kTileH + 2) * (kTileW + 2); k += blockDim.x) {
      const int hv = k / (kTileW + 2), hu = k % (kTileW + 2);
      const int64_t v = v_first + hv - 1, u = u_first + hu - 1;
      acc_t r_u = acc_t(0), r_v = acc_t(0);
      if (v >= 0 && v < s.H && u >= 0 && u < s.W) {
        const Pixel<acc_t> px = pixel_terms(depth, normal, K, mask, b, v, u, s, prm);
        if (px.valid) {
          residuals<scalar_t, acc_t, kMap>(px, grad, g_scalar, b, v * s.W + u, HW, prm, r_u, r_v);
        }
      }
      r_tile[0][hv][hu] = r_u;
      r_tile[1][hv][hu] = r_v;
    }
    __syncthreads();
    const int lv = threadIdx.x / kTileW, lu = threadIdx.x % kTileW;
    const int64_t v = v_first + lv, u = u_first + lu;
    if (v < s.H && u < s.W) {
      const int64_t p = v * s.W + u;
      const Pixel<acc_t> px = pixel_terms(depth, normal, K, mask, b, v, u, s, prm);
      acc_t g = acc_t(0), gn_x = acc_t(0), gn_y = acc_t(0), gn_z = acc_t(0);
      if (px.valid) {
        const acc_t r_u = r_tile[0][lv + 1][lu + 1], r_v = r_tile[1][lv + 1][lu + 1];
        // est2_u = -n_x Z / (f_x d), est2_v = -n_y Z / (f_y d), d = n.r; the loss has -est2_c.
        const acc_t d2 = px.d * px.d;
        g = r_u * px.nx / (px.fx * px.d) + r_v * px.ny / (px.fy * px.d);
        // d est2_u / dn = (-Z/(fx d) + n_x Z r_x/(fx d^2), n_x Z r_y/(fx d^2), n_x Z/(fx d^2)).
        const acc_t au = px.nx * px.Z / (px.fx * d2), av = px.ny * px.Z / (px.fy * d2);
        gn_x = -(r_u * (-px.Z / (px.fx * px.d) + au * px.rx) + r_v * av * px.rx);
        gn_y = -(r_u * au * px.ry + r_v * (-px.Z / (px.fy * px.d) + av * px.ry));
        gn_z = -(r_u * au + r_v * av);
      }
#pragma unroll
      for (int i2 = 0; i2 < 3; ++i2) {
#pragma unroll
        for (int j = 0; j < 3; ++j) {
          // est1_c(q) reads Z(q_v + i2 - 1, q_u + j - 1): p is that tap for q = p - (i2-1, j-1),
          // at tile position (lv + 1 - (i2-1), lu + 1 - (j-1)); outside the image r is 0.
          const int tv = lv + 2 - i2, tu = lu + 2 - j;
          g += sobel_u<acc_t>(i2, j) * r_tile[0][tv][tu] + sobel_u<acc_t>(j, i2) * r_tile[1][tv][tu];
        }
      }
      grad_depth[b * HW + p] = static_cast<scalar_t>(g);
      scalar_t* gn = grad_normal + b * 3 * HW + p;
      gn[0] = static_cast<scalar_t>(gn_x);
      gn[HW] = static_cast<scalar_t>(gn_y);
      gn[2 * HW] = static_cast<scalar_t>(gn_z);
    }
    __syncthreads();  // the next tile overwrites r_tile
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
  // Any dtype: nonzero is valid; a bool mask is read as it is (no conversion kernel per call).
  if (mask.has_value()) p.mask = (mask->scalar_type() == at::kBool ? *mask : mask->ne(0)).contiguous();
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

// The reduced loss into result and the number of valid pairs into pairs (int64); on the device.
template <typename scalar_t, typename acc_t>
void reduce_loss(const Prepared& p, const Params<acc_t>& prm, at::Tensor& pairs, at::Tensor& result) {
  const Shape& s = p.shape;
  const unsigned int blocks = blocks_for(s.B * s.H * s.W);
  auto partial_sum = at::empty({blocks}, p.depth.options().dtype(at::toOpMathType(p.depth.scalar_type())));
  auto partial_count = at::empty({blocks}, pairs.options());
  auto stream = c10::cuda::getCurrentCUDAStream();
  consistency_forward_kernel<scalar_t, acc_t, false><<<blocks, kThreads, 0, stream>>>(
      p.depth.const_data_ptr<scalar_t>(), p.normal.const_data_ptr<scalar_t>(),
      p.K.const_data_ptr<acc_t>(), mask_ptr(p), nullptr, partial_sum.mutable_data_ptr<acc_t>(),
      partial_count.mutable_data_ptr<int64_t>(), s, prm);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  consistency_total_kernel<scalar_t, acc_t><<<1, kThreads, 0, stream>>>(
      partial_sum.const_data_ptr<acc_t>(),
      partial_count.const_data_ptr<int64_t>(), blocks,
      pairs.mutable_data_ptr<int64_t>(), result.mutable_data_ptr<scalar_t>(),
      p.reduction == kReduceMean);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// The loss and the number of valid (pixel, component) pairs (0 for reduction "none").
std::tuple<at::Tensor, at::Tensor> depth_normal_consistency_forward_cuda(
    const at::Tensor& depth, const at::Tensor& normal, const at::Tensor& K,
    const c10::optional<at::Tensor>& mask, double beta, double scale, double eps,
    c10::string_view reduction) {
  c10::cuda::CUDAGuard device_guard(depth.device());
  const Prepared p = prepare(depth, normal, K, mask, reduction);
  const Shape& s = p.shape;
  const int64_t pixels = s.B * s.H * s.W;
  const auto count_options = p.depth.options().dtype(at::kLong);
  if (p.reduction == kReduceNone) {
    auto loss_map = at::empty({s.B, 2, s.H, s.W}, p.depth.options());
    auto no_count = at::zeros({}, count_options);
    if (pixels == 0) return {loss_map, no_count};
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
    return {loss_map, no_count};
  }
  if (pixels == 0) return {at::zeros({}, p.depth.options()), at::zeros({}, count_options)};
  auto result = at::empty({}, p.depth.options());
  auto pairs = at::empty({}, count_options);
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.depth.scalar_type(),
      "depth_normal_consistency_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        reduce_loss<scalar_t, acc_t>(p, params_of<acc_t>(beta, scale, eps), pairs, result);
      });
  return {result, pairs};
}

at::Tensor depth_normal_consistency_cuda(const at::Tensor& depth, const at::Tensor& normal,
                                         const at::Tensor& K, const c10::optional<at::Tensor>& mask,
                                         double beta, double scale, double eps,
                                         c10::string_view reduction) {
  return std::get<0>(
      depth_normal_consistency_forward_cuda(depth, normal, K, mask, beta, scale, eps, reduction));
}

std::tuple<at::Tensor, at::Tensor> depth_normal_consistency_backward_cuda(
    const at::Tensor& grad_in, const at::Tensor& depth, const at::Tensor& normal,
    const at::Tensor& K, const c10::optional<at::Tensor>& mask, const at::Tensor& count,
    double beta, double scale, double eps, c10::string_view reduction) {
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
  TORCH_CHECK(count.numel() == 1 && count.scalar_type() == at::kLong && count.device() == depth.device(),
              "depth_normal_consistency backward: count must be the forward's int64 count of valid "
              "pairs on ", depth.device(), ", got ", count.scalar_type(), " of shape ", count.sizes(),
              " on ", count.device());
  const auto grad = grad_in.contiguous();
  const auto pairs = count.contiguous();
  auto grad_depth = at::empty_like(p.depth);
  auto grad_normal = at::empty_like(p.normal);
  const int64_t pixels = s.B * s.H * s.W;
  if (pixels == 0) return {grad_depth, grad_normal};

  const int64_t tiles = s.B * ((s.H + kTileH - 1) / kTileH) * ((s.W + kTileW - 1) / kTileW);
  const unsigned int blocks = blocks_for(tiles * kThreads);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.depth.scalar_type(),
      "depth_normal_consistency_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        const auto prm = params_of<acc_t>(beta, scale, eps);
        const bool mean = p.reduction == kReduceMean;
        auto kernel = map ? consistency_backward_kernel<scalar_t, acc_t, true>
                          : consistency_backward_kernel<scalar_t, acc_t, false>;
        kernel<<<blocks, kThreads, 0, stream>>>(
            grad.const_data_ptr<scalar_t>(), pairs.const_data_ptr<int64_t>(), mean,
            p.depth.const_data_ptr<scalar_t>(), p.normal.const_data_ptr<scalar_t>(),
            p.K.const_data_ptr<acc_t>(), mask_ptr(p), grad_depth.mutable_data_ptr<scalar_t>(),
            grad_normal.mutable_data_ptr<scalar_t>(), s, prm);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
  return {grad_depth, grad_normal};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CUDA, m) {
  m.impl("depth_normal_consistency", &nassd::depth_normal_consistency_cuda);
  m.impl("_depth_normal_consistency_forward", &nassd::depth_normal_consistency_forward_cuda);
  m.impl("_depth_normal_consistency_backward", &nassd::depth_normal_consistency_backward_cuda);
}

// CUDA kernels of nassd::soft_argmin_depth (DPSNet's soft-argmin at image resolution, DESIGN §3.5)
// and of its backward op. With l_k the cost of plane k upsampled bilinearly to an image pixel,
// p_k = softmax_k(l_k), w_k = 1 / z_k and E = sum_k p_k w_k, the depth is 1 / max(E, floor).
//
// Forward: one thread per image pixel, two passes over the planes (max, then sum), the upsampled
// cost recomputed from its four taps; nothing of size (B,D,H,W) is written.
// Backward: a gather, no atomics (deterministic). Kernel 1 writes three numbers per image pixel
// (max m, a = dL/dE / sum, E); kernel 2 runs one thread per low-resolution voxel (b, k, i, j),
// which collects dL/dl_k = a exp(l_k - m) (w_k - E) times its bilinear weight from the image
// pixels that read it (rows f(i-1) .. f(i+1), the same for columns). Each pixel's exp is
// recomputed by the four voxels it reads, a few times the forward's arithmetic, against float
// atomics that would collide on every voxel (up to (2f-1)^2 pixels write each one).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "ops/cuda/launch.cuh"
#include "ops/soft_argmin_depth.h"

namespace nassd {
namespace {

using cuda::blocks_for;
using cuda::global_thread;
using cuda::grid_stride;
using cuda::kThreads;

struct Shape {
  int64_t B, D, h, w, factor, H, W;
};

// l_k at image pixel (ty, tx) of one sample's planes (D,h,w).
template <typename scalar_t, typename T>
__device__ __forceinline__ T upsampled(const scalar_t* __restrict__ plane, const Tap<T>& ty,
                                       const Tap<T>& tx, int64_t w) {
  const T a = static_cast<T>(plane[ty.i0 * w + tx.i0]), b = static_cast<T>(plane[ty.i0 * w + tx.i1]);
  const T c = static_cast<T>(plane[ty.i1 * w + tx.i0]), d = static_cast<T>(plane[ty.i1 * w + tx.i1]);
  return (a * (1 - tx.t) + b * tx.t) * (1 - ty.t) + (c * (1 - tx.t) + d * tx.t) * ty.t;
}

// Softmax statistics of one pixel: m = max_k l_k, s = sum_k exp(l_k - m), E = sum_k p_k w_k,
// and the floor (1% of the smallest finite plane's inverse depth).
template <typename T>
struct PixelStatistics {
  T m, s, E, floor;
};

template <typename scalar_t, typename T>
__device__ __forceinline__ PixelStatistics<T> pixel_statistics(const scalar_t* __restrict__ cost_b,
                                                               const T* __restrict__ inv_b,
                                                               const Shape& s, int64_t V,
                                                               int64_t U) {
  const Tap<T> ty = upsample_tap<T>(V, s.factor, s.h), tx = upsample_tap<T>(U, s.factor, s.w);
  const int64_t plane = s.h * s.w;
  PixelStatistics<T> st{-INFINITY, T(0), T(0), INFINITY};
  for (int64_t k = 0; k < s.D; ++k) {
    st.m = ::max(st.m, upsampled(cost_b + k * plane, ty, tx, s.w));
    const T inv = inv_b[k];
    if (inv > 0) st.floor = ::min(st.floor, inv);
  }
  st.floor *= static_cast<T>(kSoftArgminFloor);
  for (int64_t k = 0; k < s.D; ++k) {
    const T e = ::exp(upsampled(cost_b + k * plane, ty, tx, s.w) - st.m);
    st.s += e;
    st.E += e * inv_b[k];
  }
  st.E /= st.s;
  return st;
}

template <typename scalar_t, typename T>
__global__ void __launch_bounds__(kThreads)
    soft_argmin_depth_kernel(const scalar_t* __restrict__ cost, const T* __restrict__ inv,
                             T* __restrict__ depth, Shape s) {
  const int64_t n = s.B * s.H * s.W;
  for (int64_t p = global_thread(); p < n; p += grid_stride()) {
    const int64_t b = p / (s.H * s.W), V = (p / s.W) % s.H, U = p % s.W;
    const auto st = pixel_statistics(cost + b * s.D * s.h * s.w, inv + b * s.D, s, V, U);
    depth[p] = T(1) / ::max(st.E, st.floor);
  }
}

// depth = 1 / max(E, floor): dL/dE = -g / E^2 where E > floor, 0 where the floor holds.
// Writes m, a = dL/dE / s and E of every pixel to stats (3, B*H*W).
template <typename scalar_t, typename T>
__global__ void __launch_bounds__(kThreads)
    soft_argmin_statistics_kernel(const T* __restrict__ grad, const scalar_t* __restrict__ cost,
                                  const T* __restrict__ inv, T* __restrict__ stats, Shape s) {
  const int64_t n = s.B * s.H * s.W;
  for (int64_t p = global_thread(); p < n; p += grid_stride()) {
    const int64_t b = p / (s.H * s.W), V = (p / s.W) % s.H, U = p % s.W;
    const auto st = pixel_statistics(cost + b * s.D * s.h * s.w, inv + b * s.D, s, V, U);
    stats[p] = st.m;
    stats[n + p] = st.E > st.floor ? -grad[p] / (st.E * st.E * st.s) : T(0);
    stats[2 * n + p] = st.E;
  }
}

// The weight with which image coordinate V reads feature coordinate i (0 when it does not).
template <typename T>
__device__ __forceinline__ T tap_weight(const Tap<T>& tap, int64_t i) {
  return (tap.i0 == i ? 1 - tap.t : T(0)) + (tap.i1 == i ? tap.t : T(0));
}

template <typename scalar_t, typename T>
__global__ void __launch_bounds__(kThreads)
    soft_argmin_gather_kernel(const scalar_t* __restrict__ cost, const T* __restrict__ inv,
                              const T* __restrict__ stats, scalar_t* __restrict__ grad_cost,
                              Shape s) {
  const int64_t n = s.B * s.D * s.h * s.w, pixels = s.B * s.H * s.W;
  for (int64_t q = global_thread(); q < n; q += grid_stride()) {
    const int64_t j = q % s.w, i = (q / s.w) % s.h, bk = q / (s.h * s.w), b = bk / s.D;
    const scalar_t* plane = cost + bk * s.h * s.w;
    const T w_k = inv[bk];
    // Image rows and columns whose taps can reach (i, j): [f(i-1), f(i+1)) within the image.
    const int64_t V0 = ::max(int64_t(0), (i - 1) * s.factor), V1 = ::min(s.H, (i + 1) * s.factor);
    const int64_t U0 = ::max(int64_t(0), (j - 1) * s.factor), U1 = ::min(s.W, (j + 1) * s.factor);
    T sum = T(0);
    for (int64_t V = V0; V < V1; ++V) {
      const Tap<T> ty = upsample_tap<T>(V, s.factor, s.h);
      const T wy = tap_weight(ty, i);
      if (wy == T(0)) continue;
      for (int64_t U = U0; U < U1; ++U) {
        const Tap<T> tx = upsample_tap<T>(U, s.factor, s.w);
        const T wx = tap_weight(tx, j);
        if (wx == T(0)) continue;
        const int64_t p = (b * s.H + V) * s.W + U;
        const T a = stats[pixels + p];
        if (a == T(0)) continue;
        const T e = ::exp(upsampled(plane, ty, tx, s.w) - stats[p]);
        sum += wy * wx * a * e * (w_k - stats[2 * pixels + p]);
      }
    }
    grad_cost[q] = static_cast<scalar_t>(sum);
  }
}

Shape shape_of(const at::Tensor& cost, int64_t factor) {
  const int64_t h = cost.size(3), w = cost.size(4);
  return Shape{cost.size(0), cost.size(2), h, w, factor, factor * h, factor * w};
}

at::ScalarType opmath_of(const at::Tensor& cost) {
  return cost.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
}

at::Tensor soft_argmin_depth_cuda(const at::Tensor& cost_in, const at::Tensor& depths_in,
                                  int64_t factor) {
  check_soft_argmin_inputs(cost_in, depths_in, factor);
  TORCH_CHECK(cost_in.is_cuda(), "soft_argmin_depth: the CUDA kernel got cost on ", cost_in.device());
  c10::cuda::CUDAGuard device_guard(cost_in.device());
  const auto cost = cost_in.contiguous();
  const auto inv = depths_in.to(opmath_of(cost)).reciprocal().contiguous();
  const Shape s = shape_of(cost, factor);
  auto depth = at::empty({s.B, 1, s.H, s.W}, cost.options().dtype(opmath_of(cost)));
  if (depth.numel() == 0) return depth;
  TORCH_CHECK(s.D > 0, "soft_argmin_depth: cost has no planes (D = 0)");
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_depth_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    soft_argmin_depth_kernel<scalar_t, T><<<blocks_for(depth.numel()), kThreads, 0, stream>>>(
        cost.const_data_ptr<scalar_t>(), inv.const_data_ptr<T>(), depth.mutable_data_ptr<T>(), s);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return depth;
}

at::Tensor soft_argmin_depth_backward_cuda(const at::Tensor& grad_in, const at::Tensor& cost_in,
                                           const at::Tensor& depths_in, int64_t factor) {
  check_soft_argmin_inputs(cost_in, depths_in, factor);
  TORCH_CHECK(cost_in.is_cuda(), "_soft_argmin_depth_backward: the CUDA kernel got cost on ",
              cost_in.device());
  const Shape s = shape_of(cost_in, factor);
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == s.B && grad_in.size(1) == 1 &&
                  grad_in.size(2) == s.H && grad_in.size(3) == s.W,
              "_soft_argmin_depth_backward: grad must be (B,1,H,W) = (", s.B, ",1,", s.H, ",", s.W,
              "), got ", grad_in.sizes());
  TORCH_CHECK(grad_in.device() == cost_in.device(), "_soft_argmin_depth_backward: grad is on ",
              grad_in.device(), " but cost is on ", cost_in.device());
  c10::cuda::CUDAGuard device_guard(cost_in.device());
  const auto cost = cost_in.contiguous();
  const auto opmath = opmath_of(cost);
  const auto inv = depths_in.to(opmath).reciprocal().contiguous();
  const auto grad = grad_in.to(opmath).contiguous();
  auto grad_cost = at::empty_like(cost);
  if (grad_cost.numel() == 0) return grad_cost;
  auto stats = at::empty({3, s.B * s.H * s.W}, cost.options().dtype(opmath));
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, cost.scalar_type(), "soft_argmin_depth_backward_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    soft_argmin_statistics_kernel<scalar_t, T><<<blocks_for(s.B * s.H * s.W), kThreads, 0, stream>>>(
        grad.const_data_ptr<T>(), cost.const_data_ptr<scalar_t>(), inv.const_data_ptr<T>(),
        stats.mutable_data_ptr<T>(), s);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    soft_argmin_gather_kernel<scalar_t, T><<<blocks_for(grad_cost.numel()), kThreads, 0, stream>>>(
        cost.const_data_ptr<scalar_t>(), inv.const_data_ptr<T>(), stats.const_data_ptr<T>(),
        grad_cost.mutable_data_ptr<scalar_t>(), s);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return grad_cost;
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CUDA, m) {
  m.impl("soft_argmin_depth", &nassd::soft_argmin_depth_cuda);
  m.impl("_soft_argmin_depth_backward", &nassd::soft_argmin_depth_backward_cuda);
}

// CUDA kernels of nassd::normalized_slice_sum, y = s / max(|s|, eps) with s = sum_S x and the norm
// over channels (NNet's last step, DESIGN §3.2), and of its backward op.
//
// One thread per (b, pixel): it sums the S slices of each channel (threads of a warp read consecutive
// pixels), takes the norm, and writes the C channels. NNet's case, C = 3, keeps the channel sums in
// registers (kChannels = 3); any other C recomputes them in a second pass over x.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <vector>

#include "ops/cuda/launch.cuh"

namespace nassd {
namespace {

using cuda::blocks_for;
using cuda::global_thread;
using cuda::grid_stride;
using cuda::kThreads;

struct Shape {
  int64_t B, S, C, HW;
};

// s_c = sum over the S slices of x[b, :, c, pixel]; x_bp points at x[b, 0, 0, pixel].
template <typename scalar_t, typename acc_t>
__device__ __forceinline__ acc_t slice_sum(const scalar_t* __restrict__ x_bp, int64_t c,
                                           const Shape& s) {
  acc_t sum = acc_t(0);
  const scalar_t* p = x_bp + c * s.HW;
  for (int64_t k = 0; k < s.S; ++k, p += s.C * s.HW) sum += static_cast<acc_t>(*p);
  return sum;
}

// The channel sums of one pixel: cached in registers when C = kChannels is known at compile time,
// recomputed from x otherwise (kChannels = 0).
template <typename scalar_t, typename acc_t, int kChannels>
struct PixelSums {
  acc_t value[kChannels > 0 ? kChannels : 1];
  const scalar_t* x_bp;
  const Shape& s;

  __device__ __forceinline__ PixelSums(const scalar_t* x, const Shape& shape) : x_bp(x), s(shape) {
    if (kChannels > 0) {
#pragma unroll
      for (int c = 0; c < kChannels; ++c) value[c] = slice_sum<scalar_t, acc_t>(x_bp, c, s);
    }
  }
  __device__ __forceinline__ int64_t channels() const { return kChannels > 0 ? kChannels : s.C; }
  __device__ __forceinline__ acc_t operator[](int64_t c) const {
    return kChannels > 0 ? value[c] : slice_sum<scalar_t, acc_t>(x_bp, c, s);
  }
  __device__ __forceinline__ acc_t norm() const {
    acc_t sq = acc_t(0);
#pragma unroll
    for (int64_t c = 0; c < channels(); ++c) {
      const acc_t v = (*this)[c];
      sq += v * v;
    }
    return ::sqrt(sq);
  }
};

template <typename scalar_t, typename acc_t, int kChannels>
__global__ void __launch_bounds__(kThreads)
    normalized_slice_sum_kernel(const scalar_t* __restrict__ x, scalar_t* __restrict__ y, Shape s,
                                acc_t eps) {
  const int64_t n = s.B * s.HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t b = i / s.HW, hw = i % s.HW;
    const PixelSums<scalar_t, acc_t, kChannels> sums(x + b * s.S * s.C * s.HW + hw, s);
    const acc_t n_s = sums.norm();
    const acc_t denom = n_s > eps ? n_s : eps;  // F.normalize: s / max(|s|, eps)
    scalar_t* y_bp = y + b * s.C * s.HW + hw;
#pragma unroll
    for (int64_t c = 0; c < sums.channels(); ++c) y_bp[c * s.HW] = static_cast<scalar_t>(sums[c] / denom);
  }
}

// grad_s = (g - y (y.g)) / |s| where |s| > eps (the normalisation's Jacobian), g / eps where the
// denominator is the constant eps; written once per pixel to grad_s (B,1,C,H,W), which the op
// returns expanded over the slices.
template <typename scalar_t, typename acc_t, int kChannels>
__global__ void __launch_bounds__(kThreads)
    normalized_slice_sum_backward_kernel(const scalar_t* __restrict__ grad,
                                         const scalar_t* __restrict__ x,
                                         scalar_t* __restrict__ grad_s, Shape s, acc_t eps) {
  const int64_t n = s.B * s.HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t b = i / s.HW, hw = i % s.HW;
    const PixelSums<scalar_t, acc_t, kChannels> sums(x + b * s.S * s.C * s.HW + hw, s);
    const acc_t n_s = sums.norm();
    const scalar_t* g_bp = grad + b * s.C * s.HW + hw;
    scalar_t* gs_bp = grad_s + b * s.C * s.HW + hw;
    const bool normalised = n_s > eps;
    // y.g with y = s / |s| (only needed where |s| > eps).
    acc_t y_dot_g = acc_t(0);
    if (normalised) {
#pragma unroll
      for (int64_t c = 0; c < sums.channels(); ++c) {
        y_dot_g += sums[c] / n_s * static_cast<acc_t>(g_bp[c * s.HW]);
      }
    }
#pragma unroll
    for (int64_t c = 0; c < sums.channels(); ++c) {
      const acc_t g = static_cast<acc_t>(g_bp[c * s.HW]);
      gs_bp[c * s.HW] = static_cast<scalar_t>(normalised ? (g - sums[c] / n_s * y_dot_g) / n_s : g / eps);
    }
  }
}

void check_input(const at::Tensor& x) {
  TORCH_CHECK(x.dim() == 5, "normalized_slice_sum: x must be (B,S,C,H,W), got ", x.sizes());
  TORCH_CHECK(at::isFloatingType(x.scalar_type()),
              "normalized_slice_sum: x must be floating point, got ", x.scalar_type());
  TORCH_CHECK(x.is_cuda(), "normalized_slice_sum: the CUDA kernel got x on ", x.device());
}

Shape shape_of(const at::Tensor& x) {
  return Shape{x.size(0), x.size(1), x.size(2), x.size(3) * x.size(4)};
}

// Launches kernel<scalar_t, acc_t, 3> for C = 3 (sums in registers), kernel<..., 0> otherwise.
#define NASSD_LAUNCH_BY_CHANNELS(C, KERNEL, ...)                               \
  do {                                                                        \
    if ((C) == 3) {                                                           \
      KERNEL<scalar_t, acc_t, 3><<<blocks, kThreads, 0, stream>>>(__VA_ARGS__); \
    } else {                                                                  \
      KERNEL<scalar_t, acc_t, 0><<<blocks, kThreads, 0, stream>>>(__VA_ARGS__); \
    }                                                                         \
    C10_CUDA_KERNEL_LAUNCH_CHECK();                                           \
  } while (0)

at::Tensor normalized_slice_sum_cuda(const at::Tensor& x_in, double eps) {
  check_input(x_in);
  c10::cuda::CUDAGuard device_guard(x_in.device());
  const auto x = x_in.contiguous();
  const Shape s = shape_of(x);
  auto y = at::empty({s.B, s.C, x.size(3), x.size(4)}, x.options());
  if (y.numel() == 0) return y;
  const unsigned int blocks = blocks_for(s.B * s.HW);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, x.scalar_type(), "normalized_slice_sum_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        NASSD_LAUNCH_BY_CHANNELS(s.C, normalized_slice_sum_kernel, x.const_data_ptr<scalar_t>(),
                                 y.mutable_data_ptr<scalar_t>(), s, static_cast<acc_t>(eps));
      });
  return y;
}

at::Tensor normalized_slice_sum_backward_cuda(const at::Tensor& grad_in, const at::Tensor& x_in,
                                              double eps) {
  check_input(x_in);
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == x_in.size(0) &&
                  grad_in.size(1) == x_in.size(2) && grad_in.size(2) == x_in.size(3) &&
                  grad_in.size(3) == x_in.size(4),
              "normalized_slice_sum backward: grad must be (B,C,H,W) for x ", x_in.sizes(), ", got ",
              grad_in.sizes());
  TORCH_CHECK(grad_in.scalar_type() == x_in.scalar_type(), "normalized_slice_sum backward: grad dtype ",
              grad_in.scalar_type(), " differs from x dtype ", x_in.scalar_type());
  TORCH_CHECK(grad_in.device() == x_in.device(), "normalized_slice_sum backward: grad is on ",
              grad_in.device(), " but x is on ", x_in.device());
  c10::cuda::CUDAGuard device_guard(x_in.device());
  const auto x = x_in.contiguous();
  const auto grad = grad_in.contiguous();
  const Shape s = shape_of(x);
  const std::vector<int64_t> x_shape(x.sizes().begin(), x.sizes().end());
  auto grad_s = at::empty({s.B, 1, s.C, x.size(3), x.size(4)}, x.options());
  if (grad_s.numel() == 0 || s.S == 0) return grad_s.expand(x_shape);
  const unsigned int blocks = blocks_for(s.B * s.HW);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, x.scalar_type(),
      "normalized_slice_sum_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        NASSD_LAUNCH_BY_CHANNELS(s.C, normalized_slice_sum_backward_kernel,
                                 grad.const_data_ptr<scalar_t>(), x.const_data_ptr<scalar_t>(),
                                 grad_s.mutable_data_ptr<scalar_t>(), s, static_cast<acc_t>(eps));
      });
  return grad_s.expand(x_shape);
}

#undef NASSD_LAUNCH_BY_CHANNELS

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CUDA, m) {
  m.impl("normalized_slice_sum", &nassd::normalized_slice_sum_cuda);
  m.impl("_normalized_slice_sum_backward", &nassd::normalized_slice_sum_backward_cuda);
}

// CUDA kernels of nassd::plane_sweep_volume (DESIGN §3.1) and of its backward op.
//
// Forward: one thread per reference pixel and group of kPlanes consecutive planes. It projects the
// pixel once per plane (q = M (u,v,1) + w m, see plane_sweep_projection), keeps the bilinear taps in
// registers and streams all channels, so the threads of a warp write consecutive pixels of the
// volume; the ref channel read for the concat half (or the correlation) serves kPlanes planes.
// Backward: the gradient to ref is a per-thread reduction over the planes (no atomics); the gradient
// to src is the bilinear scatter of the warped channels' gradient, with atomics into an opmath
// buffer (float32 for half/bfloat16/float32, float64 for float64).
#include "ops/plane_sweep_volume.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <limits>
#include <tuple>

#include "ops/cuda/launch.cuh"

namespace nassd {
namespace {

using cuda::blocks_for;
using cuda::global_thread;
using cuda::grid_stride;
using cuda::kThreads;

constexpr int kPlanes = 4;    // planes per thread in the forward and the scatter to src
constexpr int kChannels = 8;  // channels per thread in the correlation gradient to ref

// Blocks per multiprocessor the projecting kernels are compiled for (a register cap): 4 (64
// registers, half of the multiprocessor's threads resident) for float32 opmath; 3 for the
// correlation kernels, which keep more accumulators and would spill at 64; 2 for float64.
template <typename acc_t, int kMode>
constexpr int kMinBlocks = sizeof(acc_t) == 8 ? 2 : kMode == kCorrelation ? 3 : 4;

// The four bilinear taps (y0,x0), (y0,x0+1), (y0+1,x0), (y0+1,x0+1) of one sample: offsets into a
// source channel plane, -1 for a tap outside the image (zero padding), and their weights.
template <typename acc_t>
struct Taps {
  int offset[4];
  acc_t weight[4];
};

template <typename acc_t>
__device__ __forceinline__ Taps<acc_t> no_taps() {
  Taps<acc_t> t;
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    t.offset[k] = -1;
    t.weight[k] = acc_t(0);
  }
  return t;
}

// Where reference pixel (u,v) at inverse depth w lands in the (Hs,Ws) source image, as bilinear
// taps. P is one row of plane_sweep_projection: M (row-major 3x3), then m. Depths outside (0, inf]
// (w < 0 or w = -0: behind the reference camera; NaN), points at or behind the source camera
// (q2 = w z_src <= 0) and samples whose four taps all lie outside read zero. The bounds are
// tested in floating point before any conversion to int, so huge, infinite and NaN coordinates
// (points near the source camera plane, depth 0) are safe: every comparison with NaN fails.
template <typename acc_t>
__device__ __forceinline__ Taps<acc_t> project(const acc_t* __restrict__ P, acc_t u, acc_t v,
                                               acc_t w, int Hs, int Ws) {
  const acc_t q0 = P[0] * u + P[1] * v + P[2] + w * P[9];
  const acc_t q1 = P[3] * u + P[4] * v + P[5] + w * P[10];
  const acc_t q2 = P[6] * u + P[7] * v + P[8] + w * P[11];
  if (!(w >= acc_t(0)) || signbit(w) || !(q2 > acc_t(0))) return no_taps<acc_t>();
  const acc_t x = q0 / q2, y = q1 / q2;
  if (!(x > acc_t(-1) && x < acc_t(Ws) && y > acc_t(-1) && y < acc_t(Hs))) return no_taps<acc_t>();
  const acc_t xf = ::floor(x), yf = ::floor(y);
  const int x0 = static_cast<int>(xf), y0 = static_cast<int>(yf);  // in [-1, Ws-1] x [-1, Hs-1]
  const acc_t ax = x - xf, ay = y - yf;
  const bool left = x0 >= 0, right = x0 + 1 < Ws, top = y0 >= 0, bottom = y0 + 1 < Hs;
  const int o = y0 * Ws + x0;
  Taps<acc_t> t;
  t.offset[0] = top && left ? o : -1;
  t.offset[1] = top && right ? o + 1 : -1;
  t.offset[2] = bottom && left ? o + Ws : -1;
  t.offset[3] = bottom && right ? o + Ws + 1 : -1;
  t.weight[0] = (acc_t(1) - ax) * (acc_t(1) - ay);
  t.weight[1] = ax * (acc_t(1) - ay);
  t.weight[2] = (acc_t(1) - ax) * ay;
  t.weight[3] = ax * ay;
  return t;
}

// Bilinear sample of one source channel plane; taps outside the image are skipped (not multiplied),
// as grid_sample does with zero padding.
template <typename scalar_t, typename acc_t>
__device__ __forceinline__ acc_t sample(const Taps<acc_t>& t, const scalar_t* __restrict__ plane) {
  acc_t value = acc_t(0);
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    if (t.offset[k] >= 0) value += t.weight[k] * static_cast<acc_t>(plane[t.offset[k]]);
  }
  return value;
}

// Depth of plane d for pixel hw of sample b; depths is (B,D) or, per pixel, (B,D,H,W).
template <typename acc_t>
__device__ __forceinline__ acc_t hypothesis(const acc_t* __restrict__ depths, bool per_pixel,
                                            int64_t b, int64_t d, int64_t D, int64_t hw,
                                            int64_t HW) {
  return per_pixel ? depths[(b * D + d) * HW + hw] : depths[b * D + d];
}

// The taps of planes d0 .. d0+kPlanes-1 of pixel hw (planes past D get none).
template <typename acc_t>
__device__ __forceinline__ void project_planes(Taps<acc_t> (&taps)[kPlanes],
                                               const acc_t* __restrict__ proj,
                                               const acc_t* __restrict__ depths, bool per_pixel,
                                               int64_t b, int64_t d0, int64_t D, int64_t hw,
                                               int64_t W, int64_t HW, int Hs, int Ws) {
  const acc_t u = static_cast<acc_t>(hw % W), v = static_cast<acc_t>(hw / W);
  const acc_t* P = proj + 12 * b;
#pragma unroll
  for (int k = 0; k < kPlanes; ++k) {
    const int64_t d = d0 + k;
    // w = 1/depth: the plane at infinity (depth inf) is w = 0, the pure rotation M p.
    taps[k] = d < D ? project(P, u, v, acc_t(1) / hypothesis(depths, per_pixel, b, d, D, hw, HW),
                              Hs, Ws)
                    : no_taps<acc_t>();
  }
}

struct Shape {
  int64_t B, C, D, H, W;
  int Hs, Ws;
  int64_t groups;
  bool per_pixel;
};

// out (B, Cout, D, H, W): concat Cout = 2C ([ref; warped]), warp Cout = C, correlation Cout = G.
template <typename scalar_t, typename acc_t, int kMode>
__global__ void __launch_bounds__(kThreads, kMinBlocks<acc_t, kMode>)
    plane_sweep_forward_kernel(const scalar_t* __restrict__ ref, const scalar_t* __restrict__ src,
                               const acc_t* __restrict__ proj, const acc_t* __restrict__ depths,
                               scalar_t* __restrict__ out, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t chunks = (s.D + kPlanes - 1) / kPlanes;
  const int64_t channel_stride = s.D * HW;  // between channels of out
  const int64_t n = s.B * chunks * HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, chunk = (i / HW) % chunks, b = i / (HW * chunks);
    const int64_t d0 = chunk * kPlanes;
    const int planes = static_cast<int>(s.D - d0 < kPlanes ? s.D - d0 : kPlanes);
    Taps<acc_t> taps[kPlanes];
    project_planes(taps, proj, depths, s.per_pixel, b, d0, s.D, hw, s.W, HW, s.Hs, s.Ws);
    const scalar_t* ref_c = ref + b * s.C * HW + hw;
    const scalar_t* src_c = src + b * s.C * HWs;
    if (kMode == kCorrelation) {
      // Per group, the mean over its C/G channels of ref * warped (warped kept in opmath).
      const int64_t cpg = s.C / s.groups;
      scalar_t* out_g = out + (b * s.groups * s.D + d0) * HW + hw;
      for (int64_t g = 0; g < s.groups; ++g, out_g += channel_stride) {
        acc_t acc[kPlanes] = {};
        for (int64_t c = 0; c < cpg; ++c, ref_c += HW, src_c += HWs) {
          const acc_t r = static_cast<acc_t>(*ref_c);
#pragma unroll
          for (int k = 0; k < kPlanes; ++k) acc[k] += r * sample<scalar_t, acc_t>(taps[k], src_c);
        }
#pragma unroll
        for (int k = 0; k < kPlanes; ++k) {
          if (k < planes) out_g[k * HW] = static_cast<scalar_t>(acc[k] / static_cast<acc_t>(cpg));
        }
      }
    } else {
      const int64_t out_channels = kMode == kConcat ? 2 * s.C : s.C;
      scalar_t* out_c = out + (b * out_channels * s.D + d0) * HW + hw;
      if (kMode == kConcat) {
        // The ref half: each ref value read once and written to this thread's planes.
        for (int64_t c = 0; c < s.C; ++c, out_c += channel_stride) {
          const scalar_t r = ref_c[c * HW];
#pragma unroll
          for (int k = 0; k < kPlanes; ++k) {
            if (k < planes) out_c[k * HW] = r;
          }
        }
      }
      for (int64_t c = 0; c < s.C; ++c, out_c += channel_stride, src_c += HWs) {
#pragma unroll
        for (int k = 0; k < kPlanes; ++k) {
          if (k < planes) out_c[k * HW] = static_cast<scalar_t>(sample<scalar_t, acc_t>(taps[k], src_c));
        }
      }
    }
  }
}

// concat: grad_ref[b,c] = sum_d grad[b,c,d] (the ref half of the volume). One thread per (b,c,pixel).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads)
    ref_grad_concat_kernel(const scalar_t* __restrict__ grad, scalar_t* __restrict__ grad_ref,
                           Shape s) {
  const int64_t HW = s.H * s.W, n = s.B * s.C * HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, c = (i / HW) % s.C, b = i / (HW * s.C);
    const scalar_t* g = grad + ((b * 2 * s.C + c) * s.D) * HW + hw;
    acc_t acc = acc_t(0);
#pragma unroll 4
    for (int64_t d = 0; d < s.D; ++d) acc += static_cast<acc_t>(g[d * HW]);
    grad_ref[i] = static_cast<scalar_t>(acc);
  }
}

// correlation: grad_ref[b,c] = sum_d grad[b,g(c),d] * warped[b,c,d] / (C/G). One thread per
// (b, kChannels channels, pixel); it walks all planes, projecting once per plane for its channels.
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads, kMinBlocks<acc_t, kCorrelation>)
    ref_grad_correlation_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ src,
                                const acc_t* __restrict__ proj, const acc_t* __restrict__ depths,
                                scalar_t* __restrict__ grad_ref, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t cpg = s.C / s.groups;
  const int64_t chunks = (s.C + kChannels - 1) / kChannels;
  const int64_t n = s.B * chunks * HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, chunk = (i / HW) % chunks, b = i / (HW * chunks);
    const int64_t c0 = chunk * kChannels;
    const acc_t u = static_cast<acc_t>(hw % s.W), v = static_cast<acc_t>(hw / s.W);
    const acc_t* P = proj + 12 * b;
    const scalar_t* src_b = src + b * s.C * HWs;
    const scalar_t* grad_b = grad + b * s.groups * s.D * HW + hw;
    acc_t acc[kChannels] = {};
    for (int64_t d = 0; d < s.D; ++d) {
      const Taps<acc_t> t =
          project(P, u, v, acc_t(1) / hypothesis(depths, s.per_pixel, b, d, s.D, hw, HW), s.Hs, s.Ws);
#pragma unroll
      for (int k = 0; k < kChannels; ++k) {
        const int64_t c = c0 + k;
        if (c < s.C) {
          const acc_t g = static_cast<acc_t>(grad_b[((c / cpg) * s.D + d) * HW]);
          acc[k] += g * sample<scalar_t, acc_t>(t, src_b + c * HWs);
        }
      }
    }
#pragma unroll
    for (int k = 0; k < kChannels; ++k) {
      const int64_t c = c0 + k;
      if (c < s.C) grad_ref[(b * s.C + c) * HW + hw] = static_cast<scalar_t>(acc[k] / static_cast<acc_t>(cpg));
    }
  }
}

// Bilinear scatter of the gradient of the warped source into grad_src (opmath, zero-initialised).
// One thread per (b, kPlanes planes, pixel), as in the forward; the gradient of warped[b,c,d] is
// concat grad[b,C+c,d], warp grad[b,c,d], correlation grad[b,g(c),d] * ref[b,c] / (C/G).
template <typename scalar_t, typename acc_t, int kMode>
__global__ void __launch_bounds__(kThreads, kMinBlocks<acc_t, kMode>)
    src_grad_scatter_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ ref,
                            const acc_t* __restrict__ proj, const acc_t* __restrict__ depths,
                            acc_t* __restrict__ grad_src, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t chunks = (s.D + kPlanes - 1) / kPlanes;
  const int64_t n = s.B * chunks * HW;
  const int64_t grad_channels = kMode == kConcat ? 2 * s.C : kMode == kWarp ? s.C : s.groups;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, chunk = (i / HW) % chunks, b = i / (HW * chunks);
    const int64_t d0 = chunk * kPlanes;
    const int planes = static_cast<int>(s.D - d0 < kPlanes ? s.D - d0 : kPlanes);
    Taps<acc_t> taps[kPlanes];
    project_planes(taps, proj, depths, s.per_pixel, b, d0, s.D, hw, s.W, HW, s.Hs, s.Ws);
    const scalar_t* grad_bd = grad + (b * grad_channels * s.D + d0) * HW + hw;
    acc_t* gsrc_c = grad_src + b * s.C * HWs;
    const int64_t cpg = kMode == kCorrelation ? s.C / s.groups : 1;
    for (int64_t c = 0; c < s.C; ++c, gsrc_c += HWs) {
      acc_t gw[kPlanes];
      if (kMode == kCorrelation) {
        const acc_t r = static_cast<acc_t>(ref[(b * s.C + c) * HW + hw]) / static_cast<acc_t>(cpg);
        const scalar_t* g = grad_bd + (c / cpg) * s.D * HW;
#pragma unroll
        for (int k = 0; k < kPlanes; ++k) gw[k] = k < planes ? static_cast<acc_t>(g[k * HW]) * r : acc_t(0);
      } else {
        const scalar_t* g = grad_bd + (kMode == kConcat ? s.C + c : c) * s.D * HW;
#pragma unroll
        for (int k = 0; k < kPlanes; ++k) gw[k] = k < planes ? static_cast<acc_t>(g[k * HW]) : acc_t(0);
      }
#pragma unroll
      for (int k = 0; k < kPlanes; ++k) {
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          if (taps[k].offset[j] >= 0) atomicAdd(gsrc_c + taps[k].offset[j], taps[k].weight[j] * gw[k]);
        }
      }
    }
  }
}

struct Prepared {
  at::Tensor ref, src, proj, depths;
  Shape shape;
};

// The checked, contiguous inputs, the (B,12) projection and the depths in opmath, on the device.
Prepared prepare(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& K_ref,
                 const at::Tensor& K_src, const at::Tensor& src_T_ref, const at::Tensor& depths,
                 int64_t mode, int64_t groups) {
  check_plane_sweep_inputs(ref, src, K_ref, K_src, src_T_ref, depths, mode, groups);
  TORCH_CHECK(ref.is_cuda(), "plane_sweep_volume: the CUDA kernel got tensors on ", ref.device());
  TORCH_CHECK(src.size(2) * src.size(3) <= std::numeric_limits<int>::max() &&
                  src.size(2) <= std::numeric_limits<int>::max() / 2 &&
                  src.size(3) <= std::numeric_limits<int>::max() / 2,
              "plane_sweep_volume: a source channel of ", src.size(2), "x", src.size(3),
              " pixels is too large (at most 2^31 - 1 pixels)");
  const auto acc_type = at::toOpMathType(ref.scalar_type());
  Prepared p;
  p.ref = ref.contiguous();
  p.src = src.contiguous();
  p.proj = plane_sweep_projection(K_ref, K_src, src_T_ref, acc_type);
  p.depths = depths.to(acc_type).contiguous();
  p.shape = Shape{ref.size(0),
                  ref.size(1),
                  depths.size(1),
                  ref.size(2),
                  ref.size(3),
                  static_cast<int>(src.size(2)),
                  static_cast<int>(src.size(3)),
                  mode == kCorrelation ? groups : 1,
                  depths.dim() == 4};
  return p;
}

int64_t volume_channels(int64_t mode, const Shape& s) {
  return mode == kConcat ? 2 * s.C : mode == kWarp ? s.C : s.groups;
}

template <int kMode>
void launch_forward(const Prepared& p, at::Tensor& out) {
  const Shape& s = p.shape;
  const int64_t n = s.B * ((s.D + kPlanes - 1) / kPlanes) * s.H * s.W;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.ref.scalar_type(), "plane_sweep_volume_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        plane_sweep_forward_kernel<scalar_t, acc_t, kMode><<<blocks_for(n), kThreads, 0, stream>>>(
            p.ref.const_data_ptr<scalar_t>(), p.src.const_data_ptr<scalar_t>(),
            p.proj.const_data_ptr<acc_t>(), p.depths.const_data_ptr<acc_t>(),
            out.mutable_data_ptr<scalar_t>(), s);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
}

at::Tensor plane_sweep_volume_cuda(const at::Tensor& ref, const at::Tensor& src,
                                   const at::Tensor& K_ref, const at::Tensor& K_src,
                                   const at::Tensor& src_T_ref, const at::Tensor& depths,
                                   c10::string_view mode_name, int64_t groups) {
  const int64_t mode = plane_sweep_mode(mode_name);
  c10::cuda::CUDAGuard device_guard(ref.device());
  const Prepared p = prepare(ref, src, K_ref, K_src, src_T_ref, depths, mode, groups);
  const Shape& s = p.shape;
  auto out = at::empty({s.B, volume_channels(mode, s), s.D, s.H, s.W}, p.ref.options());
  if (out.numel() == 0) return out;
  if (mode == kConcat) launch_forward<kConcat>(p, out);
  else if (mode == kWarp) launch_forward<kWarp>(p, out);
  else launch_forward<kCorrelation>(p, out);
  return out;
}

template <int kMode>
void launch_scatter(const Prepared& p, const at::Tensor& grad, at::Tensor& grad_src_acc) {
  const Shape& s = p.shape;
  const int64_t n = s.B * ((s.D + kPlanes - 1) / kPlanes) * s.H * s.W;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.ref.scalar_type(),
      "plane_sweep_volume_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        src_grad_scatter_kernel<scalar_t, acc_t, kMode><<<blocks_for(n), kThreads, 0, stream>>>(
            grad.const_data_ptr<scalar_t>(), p.ref.const_data_ptr<scalar_t>(),
            p.proj.const_data_ptr<acc_t>(), p.depths.const_data_ptr<acc_t>(),
            grad_src_acc.mutable_data_ptr<acc_t>(), s);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
}

std::tuple<at::Tensor, at::Tensor> plane_sweep_volume_backward_cuda(
    const at::Tensor& grad_in, const at::Tensor& ref, const at::Tensor& src,
    const at::Tensor& K_ref, const at::Tensor& K_src, const at::Tensor& src_T_ref,
    const at::Tensor& depths, c10::string_view mode_name, int64_t groups) {
  const int64_t mode = plane_sweep_mode(mode_name);
  c10::cuda::CUDAGuard device_guard(ref.device());
  const Prepared p = prepare(ref, src, K_ref, K_src, src_T_ref, depths, mode, groups);
  const Shape& s = p.shape;
  const std::vector<int64_t> volume_shape{s.B, volume_channels(mode, s), s.D, s.H, s.W};
  TORCH_CHECK(grad_in.sizes() == c10::IntArrayRef(volume_shape),
              "plane_sweep_volume backward: grad must have the volume's shape ", volume_shape,
              ", got ", grad_in.sizes());
  TORCH_CHECK(grad_in.scalar_type() == ref.scalar_type(), "plane_sweep_volume backward: grad dtype ",
              grad_in.scalar_type(), " differs from ref dtype ", ref.scalar_type());
  TORCH_CHECK(grad_in.device() == ref.device(), "plane_sweep_volume backward: grad is on ",
              grad_in.device(), " but ref is on ", ref.device());
  const auto grad = grad_in.contiguous();
  const auto acc_type = at::toOpMathType(ref.scalar_type());
  auto grad_ref = mode == kWarp || grad.numel() == 0 ? at::zeros_like(p.ref) : at::empty_like(p.ref);
  // Atomics need a zero-initialised buffer in opmath; float32 and float64 scatter into the result.
  auto grad_src_acc = at::zeros(p.src.sizes(), p.src.options().dtype(acc_type));
  if (grad.numel() == 0 || p.ref.numel() == 0) return {grad_ref, grad_src_acc.to(src.scalar_type())};

  auto stream = c10::cuda::getCurrentCUDAStream();
  const int64_t HW = s.H * s.W;
  if (mode == kConcat) {
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::ScalarType::Half, at::ScalarType::BFloat16, ref.scalar_type(),
        "plane_sweep_volume_backward_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          ref_grad_concat_kernel<scalar_t, acc_t><<<blocks_for(s.B * s.C * HW), kThreads, 0, stream>>>(
              grad.const_data_ptr<scalar_t>(), grad_ref.mutable_data_ptr<scalar_t>(), s);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
    launch_scatter<kConcat>(p, grad, grad_src_acc);
  } else if (mode == kWarp) {
    launch_scatter<kWarp>(p, grad, grad_src_acc);
  } else {
    const int64_t n = s.B * ((s.C + kChannels - 1) / kChannels) * HW;
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::ScalarType::Half, at::ScalarType::BFloat16, ref.scalar_type(),
        "plane_sweep_volume_backward_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          ref_grad_correlation_kernel<scalar_t, acc_t><<<blocks_for(n), kThreads, 0, stream>>>(
              grad.const_data_ptr<scalar_t>(), p.src.const_data_ptr<scalar_t>(),
              p.proj.const_data_ptr<acc_t>(), p.depths.const_data_ptr<acc_t>(),
              grad_ref.mutable_data_ptr<scalar_t>(), s);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
    launch_scatter<kCorrelation>(p, grad, grad_src_acc);
  }
  auto grad_src = grad_src_acc.scalar_type() == src.scalar_type() ? grad_src_acc
                                                                    : grad_src_acc.to(src.scalar_type());
  return {grad_ref, grad_src};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CUDA, m) {
  m.impl("plane_sweep_volume", &nassd::plane_sweep_volume_cuda);
  m.impl("_plane_sweep_volume_backward", &nassd::plane_sweep_volume_backward_cuda);
}

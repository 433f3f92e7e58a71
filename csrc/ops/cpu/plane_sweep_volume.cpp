// CPU kernels of nassd::plane_sweep_volume and nassd::_plane_sweep_volume_backward (DESIGN §3.1).
//
// A reference pixel (u,v) at inverse depth w lands at q = M (u,v,1) + w m in the source image
// (plane_sweep_projection), x = q0/q2, y = q1/q2, and src is sampled there bilinearly with zero
// padding, pixel centres at integer coordinates (grid_sample, align_corners=False, on
// (2x+1)/Ws - 1). Neither pass keeps a sampling grid: both compute the taps of a span of a few
// hundred pixels of one plane and use them for all channels, reading the source channels-last.
// The backward scatters through the taps without atomics, each thread owning whole channels.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "ops/plane_sweep_volume.h"
#include "ops/cpu/huge_pages.h"
#include "ops/cpu/isa_clones.h"

namespace nassd {
namespace {

// The four bilinear taps of one sample: the top-left tap's flat index into a (Hs,Ws) image and
// the weights of the taps base, base+1, base+Ws, base+Ws+1. The base is clamped so that all four
// lie inside the image (Hs,Ws >= 2, see sampling_source); taps that fall outside get weight 0, so
// that they can be read (forward) or accumulated into (backward) without a branch.
template <typename T>
struct BilinearTaps {
  int64_t base;
  T weight[4];
};

// Inverse depths w of the reference pixels for hypothesis d, from planes (B,D) or per-pixel
// (B,D,H,W) (sampling_inverse_depths): 1/inf = 0 is the plane at infinity, and NaN marks a
// hypothesis that samples nothing.
template <typename T>
struct InverseDepths {
  const T* w;
  int64_t D, HW;
  bool per_pixel;
};

// The taps of a span of reference pixels, as arrays so that computing them vectorises.
template <typename T>
struct SpanTaps {
  std::vector<int32_t> base;
  std::vector<T> w0, w1, w2, w3;

  explicit SpanTaps(int64_t n = 0) { resize(n); }
  void resize(int64_t n) {
    base.resize(n);
    w0.resize(n);
    w1.resize(n);
    w2.resize(n);
    w3.resize(n);
  }
  BilinearTaps<T> operator[](int64_t i) const {
    return BilinearTaps<T>{base[i], {w0[i], w1[i], w2[i], w3[i]}};
  }
};

// The two taps along one axis of an image of n >= 2 pixels for a coordinate c in (-1, n),
// without branches: the first tap i0 in [0, n-2] and the weights of i0 and i0+1 (zero padding:
// c in (-1, 0) reads only pixel 0, with weight c + 1; c in [n-1, n) only pixel n-1, with 1 - a).
template <typename T>
inline int32_t axis_taps(T c, int32_t n, T& w0, T& w1) {
  // floor(c) as a truncation of c + 1 > 0 (a conversion the vectoriser handles, unlike a call).
  const int32_t i = static_cast<int32_t>(c + T(1)) - 1;
  const T a = c - static_cast<T>(i);
  const bool low = i < 0, high = i > n - 2;
  w0 = low ? a : high ? T(0) : T(1) - a;
  w1 = low ? T(0) : high ? T(1) - a : a;
  return low ? 0 : high ? n - 2 : i;
}

// Taps of the n pixels (u0 + j, v) of one row, at inverse depths w[j] (w_stride 1) or w[0] for
// all (w_stride 0). `P` is the (12,) projection [M | m]: q = M (u,v,1) + w m, x = q0/q2,
// y = q1/q2. q = w K_src X_src, so q2 = w z_src: q2 <= 0 is a point at or behind the source
// camera (NaN, from 0 * inf, is depth 0) and samples nothing; nor does a NaN w or a sample
// outside (-1, Ws) x (-1, Hs), where all four taps are in the zero padding. The tests are made
// in floating point before any conversion to int, so huge, inf and NaN coordinates fail them.
template <typename T>
NASSD_ISA_CLONES void project_row(const T* P, int64_t u0, T v, const T* w, int64_t w_stride,
                                  int64_t n, int32_t Hs, int32_t Ws, int32_t* __restrict base,
                                  T* __restrict w0, T* __restrict w1, T* __restrict w2,
                                  T* __restrict w3) {
  const T r0 = P[1] * v + P[2], r1 = P[4] * v + P[5], r2 = P[7] * v + P[8];
  for (int64_t j = 0; j < n; ++j) {
    const T u = static_cast<T>(u0 + j), wj = w[j * w_stride];
    const T q2 = P[6] * u + r2 + wj * P[11];
    const T x = (P[0] * u + r0 + wj * P[9]) / q2;
    const T y = (P[3] * u + r1 + wj * P[10]) / q2;
    const bool ok = (q2 > T(0)) & (x > T(-1)) & (x < T(Ws)) & (y > T(-1)) & (y < T(Hs));
    T wx0, wx1, wy0, wy1;
    const int32_t x0 = axis_taps(ok ? x : T(0), Ws, wx0, wx1);
    const int32_t y0 = axis_taps(ok ? y : T(0), Hs, wy0, wy1);
    const T keep = ok ? T(1) : T(0);
    base[j] = ok ? y0 * Ws + x0 : 0;
    w0[j] = keep * wy0 * wx0;
    w1[j] = keep * wy0 * wx1;
    w2[j] = keep * wy1 * wx0;
    w3[j] = keep * wy1 * wx1;
  }
}

// Taps of the reference pixels [p0, p0 + n) (flat, row-major in a row of W) of plane d, batch b,
// row by row. The kernels work on such spans of a plane, so that every channel's rows of the
// volume and of its gradient are read and written in long contiguous runs.
template <typename T>
void span_taps(const T* P, const InverseDepths<T>& inv, int64_t b, int64_t d, int64_t p0,
               int64_t n, int64_t W, int64_t Hs, int64_t Ws, SpanTaps<T>& taps) {
  int64_t v = p0 / W, u = p0 - v * W;
  for (int64_t i = 0; i < n; u = 0, ++v) {
    const int64_t run = std::min(n - i, W - u);
    const T* w = inv.per_pixel ? inv.w + (b * inv.D + d) * inv.HW + p0 + i : inv.w + b * inv.D + d;
    project_row(P, u, static_cast<T>(v), w, inv.per_pixel ? 1 : 0, run, static_cast<int32_t>(Hs),
                static_cast<int32_t>(Ws), taps.base.data() + i, taps.w0.data() + i,
                taps.w1.data() + i, taps.w2.data() + i, taps.w3.data() + i);
    i += run;
  }
}

// Pixels per span: a (span, channels) tile of about 16 KiB (float), which stays in L1.
inline int64_t span_length(int64_t channels, int64_t HW) {
  return std::max<int64_t>(1, std::min<int64_t>(HW, std::max<int64_t>(64, 4096 / std::max<int64_t>(1, channels))));
}

// No tap inside the source image (outside it, or at or behind the source camera).
template <typename T>
inline bool no_sample(const BilinearTaps<T>& t) {
  return t.weight[0] == T(0) && t.weight[1] == T(0) && t.weight[2] == T(0) && t.weight[3] == T(0);
}

// The kernels read the source channels-last, (Hs,Ws,C) per batch in opmath: the n channels of one
// tap are contiguous (pixel `stride` apart), so sampling and scattering are loops over channels
// with one weight each, which the compiler vectorises.
template <typename T>
inline void sample_channels(const T* __restrict image, int64_t stride, int64_t Ws, int64_t n,
                            const BilinearTaps<T>& t, T* __restrict out) {
  const T* p0 = image + t.base * stride;
  const T* p1 = p0 + stride;
  const T* p2 = p0 + Ws * stride;
  const T* p3 = p2 + stride;
  const T w0 = t.weight[0], w1 = t.weight[1], w2 = t.weight[2], w3 = t.weight[3];
  for (int64_t c = 0; c < n; ++c) out[c] = w0 * p0[c] + w1 * p1[c] + w2 * p2[c] + w3 * p3[c];
}

template <typename T>
inline void axpy(T* __restrict y, const T* __restrict x, T a, int64_t n) {
  for (int64_t c = 0; c < n; ++c) y[c] += a * x[c];
}

// The adjoint of sample_channels into a channels-last (Hs,Ws,n) accumulator.
template <typename T>
inline void scatter_channels(T* image, int64_t Ws, int64_t n, const BilinearTaps<T>& t,
                             const T* __restrict grad) {
  T* p0 = image + t.base * n;
  axpy(p0, grad, t.weight[0], n);
  axpy(p0 + n, grad, t.weight[1], n);
  axpy(p0 + Ws * n, grad, t.weight[2], n);
  axpy(p0 + (Ws + 1) * n, grad, t.weight[3], n);
}

// The warped span of every channel, (n,C) in `tile`, from the taps of its n pixels.
template <typename T>
NASSD_ISA_CLONES void sample_tile(const T* __restrict image, int64_t C, int64_t Ws,
                                  const SpanTaps<T>& taps, int64_t n, T* __restrict tile) {
  for (int64_t i = 0; i < n; ++i) {
    T* t = tile + i * C;
    const BilinearTaps<T> tap = taps[i];
    if (no_sample(tap)) {
      std::fill(t, t + C, T(0));
    } else {
      sample_channels(image, C, Ws, C, tap, t);
    }
  }
}

// The backward's (n,nc) tile of the gradient of the warped channels c0..c0+nc of a span: channel
// c reads the gradient plane offset + c / div (`grad` is plane 0 of the span, planes `stride`
// apart), times `scale`.
template <typename scalar_t, typename T>
NASSD_ISA_CLONES void load_grad_tile(const scalar_t* grad, int64_t stride, int64_t offset,
                                     int64_t div, int64_t c0, int64_t nc, int64_t n, T scale,
                                     T* __restrict tile) {
  for (int64_t j = 0; j < nc; ++j) {
    const scalar_t* __restrict g = grad + (offset + (c0 + j) / div) * stride;
    for (int64_t i = 0; i < n; ++i) tile[i * nc + j] = static_cast<T>(g[i]) * scale;
  }
}

// Correlation's share of the backward of a span: out[g] is the mean over the group's channels
// of ref[c] * warped[c], so grad_ref[c] += grad[g] warped[c] / Cg and the gradient of the warped
// channel becomes grad[g] ref[c] / Cg (`tile` holds grad[g] / Cg on entry). `ref` and `acc_ref`
// point at channel c0, pixel p0 of (C,H,W) planes `HW` apart.
template <typename scalar_t, typename T>
NASSD_ISA_CLONES void correlation_span(const T* src, int64_t C, int64_t Ws, const SpanTaps<T>& taps,
                                       int64_t n, int64_t nc, const scalar_t* ref, T* acc_ref,
                                       int64_t HW, T* __restrict tile, T* __restrict warped) {
  for (int64_t i = 0; i < n; ++i) {
    const BilinearTaps<T> tap = taps[i];
    if (no_sample(tap)) continue;
    T* gt = tile + i * nc;
    sample_channels(src, C, Ws, nc, tap, warped);
    for (int64_t j = 0; j < nc; ++j) {
      acc_ref[j * HW + i] += gt[j] * warped[j];
      gt[j] *= static_cast<T>(ref[j * HW + i]);
    }
  }
}

// The adjoint of sampling for a span: the (n,nc) gradient tile into the (Hs,Ws,nc) accumulator.
template <typename T>
NASSD_ISA_CLONES void scatter_span(const SpanTaps<T>& taps, int64_t n, int64_t nc, int64_t Ws,
                                   const T* tile, T* acc) {
  for (int64_t i = 0; i < n; ++i) {
    const BilinearTaps<T> tap = taps[i];
    if (!no_sample(tap)) scatter_channels(acc, Ws, nc, tap, tile + i * nc);
  }
}

// The (n,C) tile transposed into C output rows of n values, `plane_stride` apart. By blocks of
// 16 pixels: a block's rows of the tile stay in registers/L1 while every channel's 16 values are
// written, so the stores are contiguous and the tile is read once.
template <typename T, typename scalar_t>
NASSD_ISA_CLONES void store_tile(const T* __restrict tile, int64_t n, int64_t C,
                                 scalar_t* __restrict out, int64_t plane_stride) {
  constexpr int64_t kBlock = 16;
  int64_t i0 = 0;
  for (; i0 + kBlock <= n; i0 += kBlock) {
    const T* t = tile + i0 * C;
    for (int64_t c = 0; c < C; ++c) {
      scalar_t* o = out + c * plane_stride + i0;
      for (int64_t i = 0; i < kBlock; ++i) o[i] = static_cast<scalar_t>(t[i * C + c]);
    }
  }
  for (int64_t c = 0; c < C; ++c) {
    scalar_t* o = out + c * plane_stride;
    for (int64_t i = i0; i < n; ++i) o[i] = static_cast<scalar_t>(tile[i * C + c]);
  }
}

at::ScalarType opmath_dtype(at::ScalarType t) {
  return t == at::kDouble ? at::kDouble : at::kFloat;
}

int64_t output_channels(int64_t mode, int64_t C, int64_t groups) {
  return mode == kConcat ? 2 * C : mode == kWarp ? C : groups;
}

// The taps need an image of at least 2x2 pixels. A smaller one is padded with zeros at the bottom
// and right, which samples the same values (zero padding); its gradient is cropped back.
at::Tensor sampling_source(const at::Tensor& src) {
  const int64_t Hs = src.size(2), Ws = src.size(3);
  // The taps index a source image with 32 bits (SpanTaps::base).
  TORCH_CHECK(Hs * Ws < std::numeric_limits<int32_t>::max(),
              "plane_sweep_volume: src must have fewer than 2^31 pixels per image, got ", Hs, "x", Ws);
  if (Hs >= 2 && Ws >= 2) return src.contiguous();
  auto padded = at::zeros({src.size(0), src.size(1), std::max<int64_t>(Hs, 2),
                           std::max<int64_t>(Ws, 2)}, src.options());
  padded.narrow(2, 0, Hs).narrow(3, 0, Ws).copy_(src);
  return padded;
}

// Forward, parallel over spans of pixels of every plane (b,d): the taps of the span, the warped
// span of all channels as a (span,C) tile, then one contiguous run of the output per channel.
// src_cl: (B,Hs,Ws,C) opmath; ref_cl: (B,H,W,C) opmath for correlation, else undefined.
template <typename scalar_t>
void plane_sweep_forward_kernel(const at::Tensor& ref, const at::Tensor& ref_cl,
                                const at::Tensor& src_cl, const at::Tensor& proj,
                                const at::Tensor& inv_depths, int64_t mode, int64_t groups,
                                at::Tensor& out) {
  using opmath_t = at::opmath_type<scalar_t>;
  const int64_t B = ref.size(0), C = ref.size(1), H = ref.size(2), W = ref.size(3);
  const int64_t Hs = src_cl.size(1), Ws = src_cl.size(2), D = inv_depths.size(1);
  const int64_t Cout = out.size(1), Cg = C / groups;
  const int64_t HW = H * W, HsWs = Hs * Ws;
  const scalar_t* ref_p = ref.const_data_ptr<scalar_t>();
  const opmath_t* ref_cl_p = mode == kCorrelation ? ref_cl.const_data_ptr<opmath_t>() : nullptr;
  const opmath_t* src_p = src_cl.const_data_ptr<opmath_t>();
  const opmath_t* proj_p = proj.const_data_ptr<opmath_t>();
  const InverseDepths<opmath_t> inv{inv_depths.const_data_ptr<opmath_t>(), D, HW, inv_depths.dim() == 4};
  scalar_t* out_p = out.mutable_data_ptr<scalar_t>();
  // Output plane (b, c, d) of HW values.
  auto out_plane = [&](int64_t b, int64_t c, int64_t d) {
    return out_p + ((b * Cout + c) * D + d) * HW;
  };
  const opmath_t scale = opmath_t(1) / static_cast<opmath_t>(Cg);
  const int64_t L = span_length(C, HW), spans = (HW + L - 1) / L;

  const int64_t grain = std::max<int64_t>(1, at::internal::GRAIN_SIZE / std::max<int64_t>(1, L * C));
  at::parallel_for(0, B * D * spans, grain, [&](int64_t begin, int64_t end) {
    SpanTaps<opmath_t> taps(L);
    std::vector<opmath_t> tile(L * C);  // (L,C) warped span
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / (D * spans), d = (task / spans) % D, p0 = (task % spans) * L;
      const int64_t n = std::min(L, HW - p0);
      span_taps(proj_p + 12 * b, inv, b, d, p0, n, W, Hs, Ws, taps);
      sample_tile(src_p + b * HsWs * C, C, Ws, taps, n, tile.data());
      if (mode == kCorrelation) {
        // Per group, the mean over its C/G channels of ref * warped.
        const opmath_t* r = ref_cl_p + (b * HW + p0) * C;
        for (int64_t i = 0; i < n * C; ++i) tile[i] *= r[i];
        for (int64_t g = 0; g < groups; ++g) {
          scalar_t* o = out_plane(b, g, d) + p0;
          for (int64_t i = 0; i < n; ++i) {
            const opmath_t* t = tile.data() + i * C + g * Cg;
            opmath_t acc = 0;
            for (int64_t c = 0; c < Cg; ++c) acc += t[c];
            o[i] = static_cast<scalar_t>(acc * scale);
          }
        }
        continue;
      }
      if (mode == kConcat) {
        for (int64_t c = 0; c < C; ++c) {
          std::memcpy(out_plane(b, c, d) + p0, ref_p + (b * C + c) * HW + p0, n * sizeof(scalar_t));
        }
      }
      store_tile(tile.data(), n, C, out_plane(b, mode == kConcat ? C : 0, d) + p0, D * HW);
    }
  });
}

// Backward to src (and, for correlation, to ref). Each task owns whole channels (b,c) of the
// accumulators, so the scatter through the taps needs no atomics: the B*C channels are split into
// one block per thread, and each task computes the taps span by span for its block (the
// projections are computed once per thread rather than once in all: a small cost next to the
// C/threads channels they serve). A task scatters into a channels-last accumulator of its own
// channels, copied out at the end. src_cl: (B,Hs,Ws,C) opmath. acc_ref (B,C,H,W; correlation
// only) and acc_src (B,C,Hs,Ws): zeroed opmath accumulators.
template <typename scalar_t>
void plane_sweep_backward_kernel(const at::Tensor& grad, const at::Tensor& ref,
                                 const at::Tensor& src_cl, const at::Tensor& proj,
                                 const at::Tensor& inv_depths, int64_t mode, int64_t groups,
                                 at::Tensor& acc_ref, at::Tensor& acc_src) {
  using opmath_t = at::opmath_type<scalar_t>;
  const int64_t B = ref.size(0), C = ref.size(1), H = ref.size(2), W = ref.size(3);
  const int64_t Hs = src_cl.size(1), Ws = src_cl.size(2), D = inv_depths.size(1);
  const int64_t Cout = grad.size(1), Cg = C / groups;
  const int64_t HW = H * W, HsWs = Hs * Ws;
  const scalar_t* grad_p = grad.const_data_ptr<scalar_t>();
  const scalar_t* ref_p = ref.const_data_ptr<scalar_t>();
  const opmath_t* src_p = src_cl.const_data_ptr<opmath_t>();
  const opmath_t* proj_p = proj.const_data_ptr<opmath_t>();
  const InverseDepths<opmath_t> inv{inv_depths.const_data_ptr<opmath_t>(), D, HW, inv_depths.dim() == 4};
  opmath_t* acc_ref_p = mode == kCorrelation ? acc_ref.mutable_data_ptr<opmath_t>() : nullptr;
  opmath_t* acc_src_p = acc_src.mutable_data_ptr<opmath_t>();
  const opmath_t scale = opmath_t(1) / static_cast<opmath_t>(mode == kCorrelation ? Cg : 1);
  // Plane (b, c, d) of grad.
  auto grad_plane = [&](int64_t b, int64_t c, int64_t d) {
    return grad_p + ((b * Cout + c) * D + d) * HW;
  };

  const int64_t channels = B * C;
  const int64_t grain = (channels + at::get_num_threads() - 1) / at::get_num_threads();
  at::parallel_for(0, channels, grain, [&](int64_t begin, int64_t end) {
    SpanTaps<opmath_t> taps;
    std::vector<opmath_t> acc, gtile, warped;
    for (int64_t b = begin / C; b * C < end; ++b) {
      // This task's channels [c0, c0 + nc) of batch b.
      const int64_t c0 = std::max(begin, b * C) - b * C;
      const int64_t nc = std::min(end, (b + 1) * C) - b * C - c0;
      const int64_t L = span_length(nc, HW);
      taps.resize(L);
      gtile.resize(L * nc);                // (L,nc): gradient of the warped span
      acc.assign(HsWs * nc, opmath_t(0));  // (Hs,Ws,nc)
      if (mode == kCorrelation) warped.resize(nc);
      const opmath_t* src_b = src_p + b * HsWs * C + c0;
      for (int64_t d = 0; d < D; ++d) {
        for (int64_t p0 = 0; p0 < HW; p0 += L) {
          const int64_t n = std::min(L, HW - p0);
          span_taps(proj_p + 12 * b, inv, b, d, p0, n, W, Hs, Ws, taps);
          // The gradient of the warped channel c: concat grad[C+c], warp grad[c], correlation
          // grad[c / Cg] / Cg.
          load_grad_tile(grad_plane(b, 0, d) + p0, D * HW, mode == kConcat ? C : 0,
                         mode == kCorrelation ? Cg : 1, c0, nc, n, scale, gtile.data());
          if (mode == kCorrelation) {
            correlation_span(src_b, C, Ws, taps, n, nc, ref_p + (b * C + c0) * HW + p0,
                             acc_ref_p + (b * C + c0) * HW + p0, HW, gtile.data(), warped.data());
          }
          scatter_span(taps, n, nc, Ws, gtile.data(), acc.data());
        }
      }
      for (int64_t j = 0; j < nc; ++j) {
        opmath_t* out = acc_src_p + (b * C + c0 + j) * HsWs;
        for (int64_t i = 0; i < HsWs; ++i) out[i] = acc[i * nc + j];
      }
    }
  });
}

// The inverse depths the kernels sample at, in opmath: 1 / depth where the depth is in (0, inf]
// (a point in front of the reference camera; 1/inf = 0 is the plane at infinity), NaN for a
// negative depth, -0 (1/-0 = -inf), -inf (1/-inf = -0) or NaN, which sample nothing.
at::Tensor sampling_inverse_depths(const at::Tensor& depths, at::ScalarType opmath) {
  const auto w = depths.to(opmath).reciprocal();
  const auto in_front = at::logical_and(w.ge(0), at::logical_not(at::signbit(w)));
  return at::where(in_front, w, at::full({}, std::numeric_limits<double>::quiet_NaN(), w.options()))
      .contiguous();
}

// The source channels-last in opmath, (B,Hs,Ws,C), as the kernels read it.
at::Tensor channels_last(const at::Tensor& x, at::ScalarType opmath) {
  return x.to(opmath).permute({0, 2, 3, 1}).contiguous();
}

at::Tensor plane_sweep_volume_cpu(const at::Tensor& ref_in, const at::Tensor& src_in,
                                  const at::Tensor& K_ref, const at::Tensor& K_src,
                                  const at::Tensor& src_T_ref, const at::Tensor& depths_in,
                                  c10::string_view mode_name, int64_t groups) {
  const int64_t mode = plane_sweep_mode(mode_name);
  check_plane_sweep_inputs(ref_in, src_in, K_ref, K_src, src_T_ref, depths_in, mode, groups);
  const int64_t B = ref_in.size(0), C = ref_in.size(1), H = ref_in.size(2), W = ref_in.size(3);
  const int64_t D = depths_in.size(1);
  auto out = at::empty({B, output_channels(mode, C, groups), D, H, W}, ref_in.options());
  if (out.numel() == 0) return out;
  advise_huge_pages(out);
  const auto ref = ref_in.contiguous();
  const auto src = sampling_source(src_in);
  const auto opmath = opmath_dtype(ref.scalar_type());
  const auto proj = plane_sweep_projection(K_ref, K_src, src_T_ref, opmath);
  const auto inv_depths = sampling_inverse_depths(depths_in, opmath);
  const auto src_cl = channels_last(src, opmath);
  const auto ref_cl = mode == kCorrelation ? channels_last(ref, opmath) : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, ref.scalar_type(),
                                  "plane_sweep_volume_cpu", [&] {
                                    plane_sweep_forward_kernel<scalar_t>(ref, ref_cl, src_cl, proj,
                                                                         inv_depths, mode, groups, out);
                                  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> plane_sweep_volume_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& ref_in, const at::Tensor& src_in,
    const at::Tensor& K_ref, const at::Tensor& K_src, const at::Tensor& src_T_ref,
    const at::Tensor& depths_in, c10::string_view mode_name, int64_t groups) {
  const int64_t mode = plane_sweep_mode(mode_name);
  check_plane_sweep_inputs(ref_in, src_in, K_ref, K_src, src_T_ref, depths_in, mode, groups);
  const int64_t B = ref_in.size(0), C = ref_in.size(1), H = ref_in.size(2), W = ref_in.size(3);
  const int64_t D = depths_in.size(1);
  const std::vector<int64_t> out_shape{B, output_channels(mode, C, groups), D, H, W};
  TORCH_CHECK(grad_in.sizes() == at::IntArrayRef(out_shape),
              "_plane_sweep_volume_backward: grad must have the shape of the output ", out_shape,
              ", got ", grad_in.sizes());
  TORCH_CHECK(grad_in.device() == ref_in.device(), "_plane_sweep_volume_backward: grad is on ",
              grad_in.device(), " but ref is on ", ref_in.device());
  if (grad_in.numel() == 0 || ref_in.numel() == 0) {
    return {at::zeros(ref_in.sizes(), ref_in.options()), at::zeros(src_in.sizes(), src_in.options())};
  }
  const auto grad = grad_in.to(ref_in.scalar_type()).contiguous();
  const auto ref = ref_in.contiguous();
  const auto src = sampling_source(src_in);
  const auto opmath = opmath_dtype(ref.scalar_type());
  const auto proj = plane_sweep_projection(K_ref, K_src, src_T_ref, opmath);
  const auto inv_depths = sampling_inverse_depths(depths_in, opmath);
  // Accumulators in opmath (for float and double, .to() below returns them as the gradients).
  const auto acc_options = ref.options().dtype(opmath);
  at::Tensor acc_ref = mode == kCorrelation ? at::zeros(ref.sizes(), acc_options) : at::Tensor();
  at::Tensor acc_src = at::zeros(src.sizes(), acc_options);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, ref.scalar_type(),
                                  "plane_sweep_volume_backward_cpu", [&] {
                                    plane_sweep_backward_kernel<scalar_t>(
                                        grad, ref, channels_last(src, opmath), proj, inv_depths, mode,
                                        groups, acc_ref, acc_src);
                                  });
  // Crop the padding of a source smaller than 2x2 (sampling_source); cast half/bf16 back.
  auto grad_src = acc_src.narrow(2, 0, src_in.size(2)).narrow(3, 0, src_in.size(3))
                      .to(src_in.scalar_type()).contiguous();
  at::Tensor grad_ref;
  if (mode == kConcat) {
    // out[:, :C] = ref on every plane: grad_ref = sum over D of grad[:, :C], a streaming reduction.
    grad_ref = at::sum(grad.narrow(1, 0, C), {2}, false, opmath).to(ref_in.scalar_type());
  } else if (mode == kWarp) {
    grad_ref = at::zeros(ref_in.sizes(), ref_in.options());
  } else {
    grad_ref = acc_ref.to(ref_in.scalar_type());
  }
  return {grad_ref, grad_src};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CPU, m) {
  m.impl("plane_sweep_volume", &nassd::plane_sweep_volume_cpu);
  m.impl("_plane_sweep_volume_backward", &nassd::plane_sweep_volume_backward_cpu);
}

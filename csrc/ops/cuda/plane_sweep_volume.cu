// CUDA kernels of nassd::plane_sweep_volume (DESIGN §3.1) and of its backward op.
//
// Every kernel builds the projection of its sample from K_ref, K_src and src_T_ref itself
// (projection_of: a few dozen flops per thread), so a call is one launch per pass with no ATen
// work for the cameras.
// Forward: one thread per reference pixel and group of kPlanes consecutive planes. It projects the
// pixel once per plane (q = M (u,v,1) + w m, see plane_sweep_projection), keeps the bilinear taps in
// registers and streams all channels, so the threads of a warp write consecutive pixels of the
// volume. The ref half of concat is a broadcast copy of its own, in 16-byte stores where the
// rows allow.
// Backward: the gradient to ref is a per-thread reduction over the planes (no atomics). The
// gradient to src is by default a bilinear scatter with float atomics into an opmath buffer (the
// faster of the two forms measured); NASSD_PLANE_SWEEP_SCATTER=tiled sums a block's terms in
// shared memory first (src_grad_tiled_kernel), to be measured against it. Under torch.use_deterministic_algorithms(True), plane depths
// (B,D) take a gather instead: one thread per source pixel and group of kGatherChannels channels
// walks the planes, maps the 2x2-pixel square of source positions whose taps include its pixel
// back through the inverse homography of the plane, and re-projects the reference pixels in that
// box with the forward's own arithmetic, adding weight * gradient of the samples that tap it. No
// atomics, a fixed order: the result is bitwise repeatable. Per-pixel hypotheses (B,D,H,W) have no
// homography per plane, so the deterministic setting refuses their backward.
#include "ops/plane_sweep_volume.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <climits>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <tuple>

#include "ops/cuda/launch.cuh"

namespace nassd {
namespace {

using cuda::blocks_for;
using cuda::global_thread;
using cuda::grid_stride;
using cuda::kThreads;

constexpr int kPlanes = 4;          // planes per thread in the forward and the scatter to src
constexpr int kChannels = 8;        // channels per thread in the correlation gradient to ref
constexpr int kGatherChannels = 16;  // channels per thread in the gather of the gradient to src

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

// Where reference pixel (u,v) at inverse depth w lands in the (Hs,Ws) source image: the cell
// (x0, y0) of its bilinear taps, in [-1, Ws-1] x [-1, Hs-1], and the fractions (ax, ay). P is one
// row of plane_sweep_projection: M (row-major 3x3), then m. Depths outside (0, inf] (w < 0 or
// w = -0: behind the reference camera; NaN), points at or behind the source camera
// (q2 = w z_src <= 0) and samples whose four taps all lie outside are not valid: they read zero.
// The bounds are tested in floating point before any conversion to int, so huge, infinite and NaN
// coordinates (points near the source camera plane, depth 0) are safe: every comparison with NaN
// fails.
template <typename acc_t>
struct Cell {
  bool valid;
  int x0, y0;
  acc_t ax, ay;
};

template <typename acc_t>
__device__ __forceinline__ Cell<acc_t> project_cell(const acc_t* __restrict__ P, acc_t u, acc_t v,
                                                    acc_t w, int Hs, int Ws) {
  Cell<acc_t> cell{false, 0, 0, acc_t(0), acc_t(0)};
  const acc_t q0 = P[0] * u + P[1] * v + P[2] + w * P[9];
  const acc_t q1 = P[3] * u + P[4] * v + P[5] + w * P[10];
  const acc_t q2 = P[6] * u + P[7] * v + P[8] + w * P[11];
  if (!(w >= acc_t(0)) || signbit(w) || !(q2 > acc_t(0))) return cell;
  const acc_t x = q0 / q2, y = q1 / q2;
  if (!(x > acc_t(-1) && x < acc_t(Ws) && y > acc_t(-1) && y < acc_t(Hs))) return cell;
  const acc_t xf = ::floor(x), yf = ::floor(y);
  cell.valid = true;
  cell.x0 = static_cast<int>(xf);
  cell.y0 = static_cast<int>(yf);
  cell.ax = x - xf;
  cell.ay = y - yf;
  return cell;
}

// The same sample as bilinear taps: offsets into a source channel plane (-1 outside the image).
template <typename acc_t>
__device__ __forceinline__ Taps<acc_t> project(const acc_t* __restrict__ P, acc_t u, acc_t v,
                                               acc_t w, int Hs, int Ws) {
  const Cell<acc_t> c = project_cell(P, u, v, w, Hs, Ws);
  if (!c.valid) return no_taps<acc_t>();
  const bool left = c.x0 >= 0, right = c.x0 + 1 < Ws, top = c.y0 >= 0, bottom = c.y0 + 1 < Hs;
  const int o = c.y0 * Ws + c.x0;
  Taps<acc_t> t;
  t.offset[0] = top && left ? o : -1;
  t.offset[1] = top && right ? o + 1 : -1;
  t.offset[2] = bottom && left ? o + Ws : -1;
  t.offset[3] = bottom && right ? o + Ws + 1 : -1;
  t.weight[0] = (acc_t(1) - c.ax) * (acc_t(1) - c.ay);
  t.weight[1] = c.ax * (acc_t(1) - c.ay);
  t.weight[2] = (acc_t(1) - c.ax) * c.ay;
  t.weight[3] = c.ax * c.ay;
  return t;
}

// The cameras of a call in opmath, contiguous: K_ref and K_src (B,3,3), src_T_ref (B,pose_rows,4).
template <typename acc_t>
struct Cameras {
  const acc_t* __restrict__ K_ref;
  const acc_t* __restrict__ K_src;
  const acc_t* __restrict__ pose;
  int pose_rows;
};

// Row b of plane_sweep_projection, built in the kernel: M = K_src R K_ref^-1 (row-major 3x3) in
// P[0..8], m = K_src t in P[9..11]. K_ref^-1 is taken in closed form for
// K = [[fx,0,cx],[0,fy,cy],[0,0,1]] (DESIGN §2): R K_ref^-1 has the columns R_0 / fx, R_1 / fy and
// R_2 - R_0 cx / fx - R_1 cy / fy.
template <typename acc_t>
__device__ __forceinline__ void projection_of(const Cameras<acc_t>& cam, int64_t b, acc_t (&P)[12]) {
  const acc_t* Kr = cam.K_ref + 9 * b;
  const acc_t* Ks = cam.K_src + 9 * b;
  const acc_t* T = cam.pose + int64_t{4} * cam.pose_rows * b;
  const acc_t fx = Kr[0], fy = Kr[4], cx = Kr[2], cy = Kr[5];
  acc_t A[9];  // R K_ref^-1
#pragma unroll
  for (int r = 0; r < 3; ++r) {
    const acc_t a0 = T[4 * r] / fx, a1 = T[4 * r + 1] / fy;
    A[3 * r] = a0;
    A[3 * r + 1] = a1;
    A[3 * r + 2] = T[4 * r + 2] - a0 * cx - a1 * cy;
  }
#pragma unroll
  for (int r = 0; r < 3; ++r) {
#pragma unroll
    for (int c = 0; c < 3; ++c) {
      P[3 * r + c] = Ks[3 * r] * A[c] + Ks[3 * r + 1] * A[3 + c] + Ks[3 * r + 2] * A[6 + c];
    }
    P[9 + r] = Ks[3 * r] * T[3] + Ks[3 * r + 1] * T[7] + Ks[3 * r + 2] * T[11];
  }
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

// The taps of planes d0 .. d0+kPlanes-1 of pixel hw (planes past D get none); P is row b of the
// projection.
template <typename acc_t>
__device__ __forceinline__ void project_planes(Taps<acc_t> (&taps)[kPlanes], const acc_t (&P)[12],
                                               const acc_t* __restrict__ depths, bool per_pixel,
                                               int64_t b, int64_t d0, int64_t D, int64_t hw,
                                               int64_t W, int64_t HW, int Hs, int Ws) {
  const acc_t u = static_cast<acc_t>(hw % W), v = static_cast<acc_t>(hw / W);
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

// out (B, Cout, D, H, W): concat Cout = 2C ([ref; warped], this kernel writes the warped half and
// broadcast_ref_kernel the ref half), warp Cout = C, correlation Cout = G.
template <typename scalar_t, typename acc_t, int kMode>
__global__ void __launch_bounds__(kThreads, kMinBlocks<acc_t, kMode>)
    plane_sweep_forward_kernel(const scalar_t* __restrict__ ref, const scalar_t* __restrict__ src,
                               Cameras<acc_t> cam, const acc_t* __restrict__ depths,
                               scalar_t* __restrict__ out, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t chunks = (s.D + kPlanes - 1) / kPlanes;
  const int64_t channel_stride = s.D * HW;  // between channels of out
  const int64_t n = s.B * chunks * HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, chunk = (i / HW) % chunks, b = i / (HW * chunks);
    const int64_t d0 = chunk * kPlanes;
    const int planes = static_cast<int>(s.D - d0 < kPlanes ? s.D - d0 : kPlanes);
    acc_t P[12];
    projection_of(cam, b, P);
    Taps<acc_t> taps[kPlanes];
    project_planes(taps, P, depths, s.per_pixel, b, d0, s.D, hw, s.W, HW, s.Hs, s.Ws);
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
      // concat: the warped half starts at channel C.
      const int64_t out_channels = kMode == kConcat ? 2 * s.C : s.C;
      scalar_t* out_c = out + (b * out_channels * s.D + d0) * HW + hw +
                        (kMode == kConcat ? s.C * channel_stride : 0);
      for (int64_t c = 0; c < s.C; ++c, out_c += channel_stride, src_c += HWs) {
#pragma unroll
        for (int k = 0; k < kPlanes; ++k) {
          if (k < planes) out_c[k * HW] = static_cast<scalar_t>(sample<scalar_t, acc_t>(taps[k], src_c));
        }
      }
    }
  }
}

// The ref half of concat, out[b, c, d, :] = ref[b, c, :] for c < C, copied in units of unit_t
// (16 bytes where a channel row of H*W values and both pointers allow). `row` is the units per
// channel row; one thread per unit of the output's ref half.
template <typename unit_t>
__global__ void __launch_bounds__(kThreads)
    broadcast_ref_kernel(const unit_t* __restrict__ ref, unit_t* __restrict__ out, int64_t C,
                         int64_t D, int64_t row, int64_t n) {
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t r = i % row, out_row = i / row;  // out_row = (b C + c) D + d
    const int64_t d = out_row % D, bc = out_row / D, b = bc / C;
    out[((bc + b * C) * D + d) * row + r] = ref[bc * row + r];
  }
}

// Reference pixels (inclusive rows v0..v1, columns u0..u1; empty when u0 > u1) whose sample at
// inverse depth w can tap source pixel (xs, ys): the samples in [xs-1, xs+1) x [ys-1, ys+1).
// With H = M + w m e3^T (q = H (u,v,1)), a sample (x, y) in front of the source camera comes from
// H^-1 (x, y, 1) / h2 with h2 = (H^-1 (x, y, 1))_2 > 0 (h2 = 1 / q2). When h2 > 0 at the four
// corners of the square it is positive on all of it and the preimage is the convex quadrilateral
// of the corners' images: their bounding box, widened by half a pixel against rounding (a sample
// missed by rounding lies on the square's border, where its weight is 0). When h2 <= 0 at all
// four nothing lands there; otherwise (the square straddles the plane's horizon) and for a
// singular or non-finite H the whole image is searched. The caller re-projects every candidate,
// so the box only has to contain the true preimage.
struct Box {
  int u0, u1, v0, v1;
};

template <typename acc_t>
__device__ __forceinline__ Box reference_box(const acc_t (&P)[12], acc_t w, int xs, int ys, int H,
                                             int W) {
  const Box whole{0, W - 1, 0, H - 1}, none{0, -1, 0, -1};
  const acc_t h0 = P[0], h1 = P[1], h2 = P[2] + w * P[9];
  const acc_t h3 = P[3], h4 = P[4], h5 = P[5] + w * P[10];
  const acc_t h6 = P[6], h7 = P[7], h8 = P[8] + w * P[11];
  // adj(H) = det(H) H^-1, row-major.
  const acc_t a00 = h4 * h8 - h5 * h7, a01 = h2 * h7 - h1 * h8, a02 = h1 * h5 - h2 * h4;
  const acc_t a10 = h5 * h6 - h3 * h8, a11 = h0 * h8 - h2 * h6, a12 = h2 * h3 - h0 * h5;
  const acc_t a20 = h3 * h7 - h4 * h6, a21 = h1 * h6 - h0 * h7, a22 = h0 * h4 - h1 * h3;
  const acc_t det = h0 * a00 + h1 * a10 + h2 * a20;
  if (!(::isfinite(det)) || det == acc_t(0)) return whole;
  const acc_t sign = det > acc_t(0) ? acc_t(1) : acc_t(-1);  // sign of h2 = e2 / det
  acc_t umin = acc_t(0), umax = acc_t(0), vmin = acc_t(0), vmax = acc_t(0);
  int positive = 0;
#pragma unroll
  for (int corner = 0; corner < 4; ++corner) {
    const acc_t x = static_cast<acc_t>(xs + (corner & 1 ? 1 : -1));
    const acc_t y = static_cast<acc_t>(ys + (corner & 2 ? 1 : -1));
    const acc_t e0 = a00 * x + a01 * y + a02, e1 = a10 * x + a11 * y + a12;
    const acc_t e2 = a20 * x + a21 * y + a22;
    if (!(::isfinite(e0) && ::isfinite(e1) && ::isfinite(e2))) return whole;
    if (!(sign * e2 > acc_t(0))) continue;
    const acc_t u = e0 / e2, v = e1 / e2;
    umin = positive ? ::fmin(umin, u) : u;
    umax = positive ? ::fmax(umax, u) : u;
    vmin = positive ? ::fmin(vmin, v) : v;
    vmax = positive ? ::fmax(vmax, v) : v;
    ++positive;
  }
  if (positive == 0) return none;
  if (positive < 4) return whole;
  // Clamped in floating point before the conversion to int (the images of far corners are huge).
  const acc_t lo_u = ::ceil(::fmax(umin - acc_t(0.5), acc_t(0)));
  const acc_t hi_u = ::floor(::fmin(umax + acc_t(0.5), static_cast<acc_t>(W - 1)));
  const acc_t lo_v = ::ceil(::fmax(vmin - acc_t(0.5), acc_t(0)));
  const acc_t hi_v = ::floor(::fmin(vmax + acc_t(0.5), static_cast<acc_t>(H - 1)));
  if (!(lo_u <= hi_u && lo_v <= hi_v)) return none;
  return Box{static_cast<int>(lo_u), static_cast<int>(hi_u), static_cast<int>(lo_v),
             static_cast<int>(hi_v)};
}

// Gradient to src for plane depths (B,D), in gather form: grad_src[b,c,s] = sum over planes d and
// reference pixels p whose sample taps s of tap weight * gradient of warped[b,c,d,p] (concat
// grad[b,C+c,d,p], warp grad[b,c,d,p], correlation grad[b,g(c),d,p] * ref[b,c,p] / (C/G)).
// One thread per (b, kGatherChannels channels, source pixel); the taps come from the forward's own
// project(), so the terms are the scatter's, added in a fixed order.
template <typename scalar_t, typename acc_t, int kMode>
__global__ void __launch_bounds__(kThreads, kMinBlocks<acc_t, kCorrelation>)
    src_grad_gather_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ ref,
                           Cameras<acc_t> cam, const acc_t* __restrict__ depths,
                           scalar_t* __restrict__ grad_src, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t chunks = (s.C + kGatherChannels - 1) / kGatherChannels;
  const int64_t n = s.B * chunks * HWs;
  const int64_t grad_channels = kMode == kConcat ? 2 * s.C : kMode == kWarp ? s.C : s.groups;
  const int64_t cpg = kMode == kCorrelation ? s.C / s.groups : 1;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hws = i % HWs, chunk = (i / HWs) % chunks, b = i / (HWs * chunks);
    const int64_t c0 = chunk * kGatherChannels;
    const int xs = static_cast<int>(hws % s.Ws), ys = static_cast<int>(hws / s.Ws);
    acc_t P[12];
    projection_of(cam, b, P);
    const scalar_t* ref_b = ref + b * s.C * HW;
    acc_t acc[kGatherChannels] = {};
    for (int64_t d = 0; d < s.D; ++d) {
      const acc_t w = acc_t(1) / depths[b * s.D + d];
      const Box box = reference_box(P, w, xs, ys, static_cast<int>(s.H), static_cast<int>(s.W));
      const scalar_t* grad_d = grad + (b * grad_channels * s.D + d) * HW;
      for (int v = box.v0; v <= box.v1; ++v) {
        for (int u = box.u0; u <= box.u1; ++u) {
          const Taps<acc_t> t = project(P, static_cast<acc_t>(u), static_cast<acc_t>(v), w, s.Hs, s.Ws);
          acc_t weight = acc_t(0);
          bool hit = false;
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            if (t.offset[k] == hws) {
              weight += t.weight[k];
              hit = true;
            }
          }
          if (!hit) continue;
          const int64_t p = int64_t{v} * s.W + u;
#pragma unroll
          for (int k = 0; k < kGatherChannels; ++k) {
            const int64_t c = c0 + k;
            if (c >= s.C) break;
            if (kMode == kCorrelation) {
              const acc_t r = static_cast<acc_t>(ref_b[c * HW + p]) / static_cast<acc_t>(cpg);
              acc[k] += weight * (static_cast<acc_t>(grad_d[(c / cpg) * s.D * HW + p]) * r);
            } else {
              const int64_t gc = kMode == kConcat ? s.C + c : c;
              acc[k] += weight * static_cast<acc_t>(grad_d[gc * s.D * HW + p]);
            }
          }
        }
      }
    }
#pragma unroll
    for (int k = 0; k < kGatherChannels; ++k) {
      const int64_t c = c0 + k;
      if (c < s.C) grad_src[(b * s.C + c) * HWs + hws] = static_cast<scalar_t>(acc[k]);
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
                                Cameras<acc_t> cam, const acc_t* __restrict__ depths,
                                scalar_t* __restrict__ grad_ref, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t cpg = s.C / s.groups;
  const int64_t chunks = (s.C + kChannels - 1) / kChannels;
  const int64_t n = s.B * chunks * HW;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, chunk = (i / HW) % chunks, b = i / (HW * chunks);
    const int64_t c0 = chunk * kChannels;
    const acc_t u = static_cast<acc_t>(hw % s.W), v = static_cast<acc_t>(hw / s.W);
    acc_t P[12];
    projection_of(cam, b, P);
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

// Per-pixel depths (B,D,H,W): bilinear scatter of the gradient of the warped source into grad_src
// (opmath, zero-initialised). One thread per (b, kPlanes planes, pixel), as in the forward; the gradient of warped[b,c,d] is
// concat grad[b,C+c,d], warp grad[b,c,d], correlation grad[b,g(c),d] * ref[b,c] / (C/G).
template <typename scalar_t, typename acc_t, int kMode>
__global__ void __launch_bounds__(kThreads, kMinBlocks<acc_t, kMode>)
    src_grad_scatter_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ ref,
                            Cameras<acc_t> cam, const acc_t* __restrict__ depths,
                            acc_t* __restrict__ grad_src, Shape s) {
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t chunks = (s.D + kPlanes - 1) / kPlanes;
  const int64_t n = s.B * chunks * HW;
  const int64_t grad_channels = kMode == kConcat ? 2 * s.C : kMode == kWarp ? s.C : s.groups;
  for (int64_t i = global_thread(); i < n; i += grid_stride()) {
    const int64_t hw = i % HW, chunk = (i / HW) % chunks, b = i / (HW * chunks);
    const int64_t d0 = chunk * kPlanes;
    const int planes = static_cast<int>(s.D - d0 < kPlanes ? s.D - d0 : kPlanes);
    acc_t P[12];
    projection_of(cam, b, P);
    Taps<acc_t> taps[kPlanes];
    project_planes(taps, P, depths, s.per_pixel, b, d0, s.D, hw, s.W, HW, s.Hs, s.Ws);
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

// Gradient to src, the scatter through shared memory (NASSD_PLANE_SWEEP_SCATTER=tiled). A block
// takes a kTileW x kTileH tile of reference pixels and kTilePlanes consecutive planes. Their
// samples fall in a small box of source cells (the tile's image, widened by the parallax over
// the planes); the block finds that box, accumulates the bilinear terms of kTileChannels
// channels into it with shared-memory atomics, and adds each non-zero cell to grad_src with one
// global atomic: a global atomic per touched source pixel and channel instead of four per sample.
// A block whose box exceeds the shared buffer adds its terms to grad_src directly, as
// src_grad_scatter_kernel does. The terms are the scatter's: the same sum in another order.
constexpr int kTileW = 32;
constexpr int kTileH = kThreads / kTileW;
constexpr int kTilePlanes = 16;
constexpr int kTileChannels = 4;
constexpr int kTileBytes = 40 * 1024;  // dynamic shared memory per block (5 blocks per H100 SM)

template <typename scalar_t, typename acc_t, int kMode>
__global__ void __launch_bounds__(kThreads)
    src_grad_tiled_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ ref,
                          Cameras<acc_t> cam, const acc_t* __restrict__ depths,
                          acc_t* __restrict__ grad_src, Shape s, int64_t tiles_x, int64_t tiles_y) {
  extern __shared__ __align__(16) unsigned char tile_bytes[];
  acc_t* tile = reinterpret_cast<acc_t*>(tile_bytes);
  constexpr int64_t kCapacity = kTileBytes / (kTileChannels * sizeof(acc_t));  // cells per channel
  __shared__ int box[4];  // lowest x0, highest x0, lowest y0, highest y0 of the valid samples
  const int64_t HW = s.H * s.W, HWs = int64_t{s.Hs} * s.Ws;
  const int64_t groups = (s.D + kTilePlanes - 1) / kTilePlanes;
  const int64_t tiles = tiles_x * tiles_y;
  const int64_t items = s.B * tiles * groups;
  const int64_t grad_channels = kMode == kConcat ? 2 * s.C : kMode == kWarp ? s.C : s.groups;
  const int64_t cpg = kMode == kCorrelation ? s.C / s.groups : 1;
  const int64_t tu = threadIdx.x % kTileW, tv = threadIdx.x / kTileW;
  for (int64_t item = blockIdx.x; item < items; item += gridDim.x) {
    // Tiles vary fastest: blocks running at once add into different parts of the source.
    const int64_t t = item % tiles, group = (item / tiles) % groups, b = item / (groups * tiles);
    const int64_t d0 = group * kTilePlanes;
    const int planes = static_cast<int>(s.D - d0 < kTilePlanes ? s.D - d0 : kTilePlanes);
    const int64_t u = (t % tiles_x) * kTileW + tu, v = (t / tiles_x) * kTileH + tv;
    const bool inside = u < s.W && v < s.H;
    const int64_t hw = v * s.W + u;
    const acc_t uf = static_cast<acc_t>(u), vf = static_cast<acc_t>(v);
    acc_t P[12];
    projection_of(cam, b, P);
    const auto cell_of = [&](int k) {
      return project_cell(P, uf, vf, acc_t(1) / hypothesis(depths, s.per_pixel, b, d0 + k, s.D, hw, HW),
                          s.Hs, s.Ws);
    };

    if (threadIdx.x == 0) {
      box[0] = INT_MAX;
      box[1] = INT_MIN;
      box[2] = INT_MAX;
      box[3] = INT_MIN;
    }
    __syncthreads();
    if (inside) {
      int x_lo = INT_MAX, x_hi = INT_MIN, y_lo = INT_MAX, y_hi = INT_MIN;
      for (int k = 0; k < planes; ++k) {
        const Cell<acc_t> c = cell_of(k);
        if (!c.valid) continue;
        x_lo = ::min(x_lo, c.x0);
        x_hi = ::max(x_hi, c.x0);
        y_lo = ::min(y_lo, c.y0);
        y_hi = ::max(y_hi, c.y0);
      }
      if (x_lo <= x_hi) {
        atomicMin(&box[0], x_lo);
        atomicMax(&box[1], x_hi);
        atomicMin(&box[2], y_lo);
        atomicMax(&box[3], y_hi);
      }
    }
    __syncthreads();
    const int bx = box[0], by = box[2];
    const bool any = box[0] <= box[1];
    // The taps of cell (x0, y0) reach x0 + 1 and y0 + 1.
    const int64_t fw = any ? int64_t{box[1]} - bx + 2 : 0, fh = any ? int64_t{box[3]} - by + 2 : 0;
    __syncthreads();  // every thread has read box before the next item resets it
    if (!any) continue;
    const int64_t cells = fw * fh;
    const bool shared = cells <= kCapacity;

    for (int64_t c0 = 0; c0 < s.C; c0 += kTileChannels) {
      const int nc = static_cast<int>(s.C - c0 < kTileChannels ? s.C - c0 : kTileChannels);
      acc_t r[kTileChannels];  // correlation: ref[b, c] / (C/G), the factor of its gradient
#pragma unroll
      for (int j = 0; j < kTileChannels; ++j) {
        r[j] = kMode == kCorrelation && inside && j < nc
                   ? static_cast<acc_t>(ref[(b * s.C + c0 + j) * HW + hw]) / static_cast<acc_t>(cpg)
                   : acc_t(0);
      }
      if (shared) {
        for (int64_t i = threadIdx.x; i < cells * nc; i += blockDim.x) tile[i] = acc_t(0);
        __syncthreads();
      }
      if (inside) {
        for (int k = 0; k < planes; ++k) {
          const Cell<acc_t> c = cell_of(k);
          if (!c.valid) continue;
          const acc_t w00 = (acc_t(1) - c.ax) * (acc_t(1) - c.ay), w01 = c.ax * (acc_t(1) - c.ay);
          const acc_t w10 = (acc_t(1) - c.ax) * c.ay, w11 = c.ax * c.ay;
          const scalar_t* grad_d = grad + (b * grad_channels * s.D + d0 + k) * HW + hw;
#pragma unroll
          for (int j = 0; j < kTileChannels; ++j) {
            if (j >= nc) break;
            const int64_t ch = c0 + j;
            const acc_t g = kMode == kCorrelation
                                ? static_cast<acc_t>(grad_d[(ch / cpg) * s.D * HW]) * r[j]
                                : static_cast<acc_t>(grad_d[(kMode == kConcat ? s.C + ch : ch) * s.D * HW]);
            if (shared) {
              acc_t* taps = tile + j * cells + (c.y0 - by) * fw + (c.x0 - bx);
              atomicAdd(taps, w00 * g);
              atomicAdd(taps + 1, w01 * g);
              atomicAdd(taps + fw, w10 * g);
              atomicAdd(taps + fw + 1, w11 * g);
            } else {
              acc_t* plane = grad_src + (b * s.C + ch) * HWs;
              const int64_t o = int64_t{c.y0} * s.Ws + c.x0;
              const bool left = c.x0 >= 0, right = c.x0 + 1 < s.Ws;
              const bool top = c.y0 >= 0, bottom = c.y0 + 1 < s.Hs;
              if (top && left) atomicAdd(plane + o, w00 * g);
              if (top && right) atomicAdd(plane + o + 1, w01 * g);
              if (bottom && left) atomicAdd(plane + o + s.Ws, w10 * g);
              if (bottom && right) atomicAdd(plane + o + s.Ws + 1, w11 * g);
            }
          }
        }
      }
      if (shared) {
        __syncthreads();
        // Cells outside the image hold the taps that zero padding drops; zeros add nothing.
        for (int64_t i = threadIdx.x; i < cells * nc; i += blockDim.x) {
          const acc_t value = tile[i];
          if (value == acc_t(0)) continue;
          const int64_t j = i / cells, cell = i % cells;
          const int64_t x = bx + cell % fw, y = by + cell / fw;
          if (x >= 0 && x < s.Ws && y >= 0 && y < s.Hs) {
            atomicAdd(grad_src + (b * s.C + c0 + j) * HWs + y * s.Ws + x, value);
          }
        }
        __syncthreads();  // the buffer is zeroed again for the next channels
      }
    }
  }
}

struct Prepared {
  at::Tensor ref, src, K_ref, K_src, pose, depths;
  Shape shape;
};

// The checked, contiguous inputs, with the cameras and depths in opmath (no copy when they already
// are contiguous opmath tensors: then the call does no ATen work besides its outputs).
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
  TORCH_CHECK(ref.size(2) <= std::numeric_limits<int>::max() / 2 &&
                  ref.size(3) <= std::numeric_limits<int>::max() / 2,
              "plane_sweep_volume: a reference image of ", ref.size(2), "x", ref.size(3),
              " pixels is too large");
  const auto acc_type = at::toOpMathType(ref.scalar_type());
  // The projection is computed with autocast excluded, as on the CPU (DESIGN §7).
  c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::autocast_dispatch_keyset);
  Prepared p;
  p.ref = ref.contiguous();
  p.src = src.contiguous();
  p.K_ref = K_ref.to(acc_type).contiguous();
  p.K_src = K_src.to(acc_type).contiguous();
  p.pose = src_T_ref.to(acc_type).contiguous();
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

template <typename acc_t>
Cameras<acc_t> cameras_of(const Prepared& p) {
  return Cameras<acc_t>{p.K_ref.const_data_ptr<acc_t>(), p.K_src.const_data_ptr<acc_t>(),
                        p.pose.const_data_ptr<acc_t>(), static_cast<int>(p.pose.size(1))};
}

int64_t volume_channels(int64_t mode, const Shape& s) {
  return mode == kConcat ? 2 * s.C : mode == kWarp ? s.C : s.groups;
}

// The ref half of concat: broadcast_ref_kernel in the widest unit (16, 8, 4 or 2 bytes) that
// divides a channel row and the alignment of both pointers.
void launch_broadcast_ref(const Prepared& p, at::Tensor& out) {
  const Shape& s = p.shape;
  const int64_t row_bytes = s.H * s.W * static_cast<int64_t>(p.ref.element_size());
  const auto in_addr = reinterpret_cast<std::uintptr_t>(p.ref.const_data_ptr());
  const auto out_addr = reinterpret_cast<std::uintptr_t>(out.mutable_data_ptr());
  int64_t unit = 16;
  while (unit > 2 && (row_bytes % unit != 0 || in_addr % unit != 0 || out_addr % unit != 0)) unit /= 2;
  const int64_t row = row_bytes / unit, n = s.B * s.C * s.D * row;
  auto stream = c10::cuda::getCurrentCUDAStream();
  const unsigned int blocks = blocks_for(n);
  const auto launch = [&](auto unit_value) {
    using unit_t = decltype(unit_value);
    broadcast_ref_kernel<unit_t><<<blocks, kThreads, 0, stream>>>(
        static_cast<const unit_t*>(p.ref.const_data_ptr()), static_cast<unit_t*>(out.mutable_data_ptr()),
        s.C, s.D, row, n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (unit == 16) launch(uint4{});
  else if (unit == 8) launch(uint2{});
  else if (unit == 4) launch(uint32_t{});
  else launch(uint16_t{});
}

template <int kMode>
void launch_forward(const Prepared& p, at::Tensor& out) {
  const Shape& s = p.shape;
  const int64_t n = s.B * ((s.D + kPlanes - 1) / kPlanes) * s.H * s.W;
  if (kMode == kConcat) launch_broadcast_ref(p, out);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.ref.scalar_type(), "plane_sweep_volume_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        plane_sweep_forward_kernel<scalar_t, acc_t, kMode><<<blocks_for(n), kThreads, 0, stream>>>(
            p.ref.const_data_ptr<scalar_t>(), p.src.const_data_ptr<scalar_t>(), cameras_of<acc_t>(p),
            p.depths.const_data_ptr<acc_t>(), out.mutable_data_ptr<scalar_t>(), s);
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

// Which scatter computes the gradient to src (outside the deterministic setting):
// NASSD_PLANE_SWEEP_SCATTER=atomic (the default: src_grad_scatter_kernel) or tiled
// (src_grad_tiled_kernel). Read at every call, so a benchmark can time both in one process.
bool tiled_scatter() {
  const char* choice = std::getenv("NASSD_PLANE_SWEEP_SCATTER");
  if (choice == nullptr || *choice == '\0' || std::strcmp(choice, "atomic") == 0) return false;
  TORCH_CHECK(std::strcmp(choice, "tiled") == 0,
              "NASSD_PLANE_SWEEP_SCATTER must be 'atomic' or 'tiled', got '", choice, "'");
  return true;
}

// The gradient to src: by default the scatter with atomics (measured faster than the gather on an
// H200: 1.95 vs 3.44 ms forward+backward at 4x32x64x120x160); under
// torch.use_deterministic_algorithms(True) the gather for plane depths (bitwise repeatable), and
// an error for per-pixel depths, which have no homography per plane to gather through.
template <int kMode>
at::Tensor src_gradient(const Prepared& p, const at::Tensor& grad) {
  const Shape& s = p.shape;
  auto stream = c10::cuda::getCurrentCUDAStream();
  if (!s.per_pixel && at::globalContext().deterministicAlgorithms()) {
    auto grad_src = at::empty_like(p.src);
    const int64_t n = s.B * ((s.C + kGatherChannels - 1) / kGatherChannels) * s.Hs * s.Ws;
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::ScalarType::Half, at::ScalarType::BFloat16, p.ref.scalar_type(),
        "plane_sweep_volume_backward_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          src_grad_gather_kernel<scalar_t, acc_t, kMode><<<blocks_for(n), kThreads, 0, stream>>>(
              grad.const_data_ptr<scalar_t>(), p.ref.const_data_ptr<scalar_t>(), cameras_of<acc_t>(p),
              p.depths.const_data_ptr<acc_t>(), grad_src.mutable_data_ptr<scalar_t>(), s);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
    return grad_src;
  }
  at::globalContext().alertNotDeterministic(
      "plane_sweep_volume backward on CUDA with per-pixel depths (B,D,H,W) (plane depths (B,D) "
      "have a deterministic backward)");
  // Atomics need a zero-initialised buffer in opmath; float32 and float64 scatter into the result.
  auto grad_src_acc = at::zeros(p.src.sizes(), p.src.options().dtype(at::toOpMathType(p.src.scalar_type())));
  const bool tiled = tiled_scatter();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::ScalarType::Half, at::ScalarType::BFloat16, p.ref.scalar_type(),
      "plane_sweep_volume_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        if (tiled) {
          const int64_t tiles_x = (s.W + kTileW - 1) / kTileW, tiles_y = (s.H + kTileH - 1) / kTileH;
          const int64_t items = s.B * tiles_x * tiles_y * ((s.D + kTilePlanes - 1) / kTilePlanes);
          src_grad_tiled_kernel<scalar_t, acc_t, kMode>
              <<<blocks_for(items * kThreads), kThreads, kTileBytes, stream>>>(
                  grad.const_data_ptr<scalar_t>(), p.ref.const_data_ptr<scalar_t>(),
                  cameras_of<acc_t>(p), p.depths.const_data_ptr<acc_t>(),
                  grad_src_acc.mutable_data_ptr<acc_t>(), s, tiles_x, tiles_y);
        } else {
          const int64_t n = s.B * ((s.D + kPlanes - 1) / kPlanes) * s.H * s.W;
          src_grad_scatter_kernel<scalar_t, acc_t, kMode><<<blocks_for(n), kThreads, 0, stream>>>(
              grad.const_data_ptr<scalar_t>(), p.ref.const_data_ptr<scalar_t>(), cameras_of<acc_t>(p),
              p.depths.const_data_ptr<acc_t>(), grad_src_acc.mutable_data_ptr<acc_t>(), s);
        }
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
  return grad_src_acc.scalar_type() == p.src.scalar_type() ? grad_src_acc
                                                           : grad_src_acc.to(p.src.scalar_type());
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
  // Nothing reaches src (or ref) from an empty volume: zero gradients.
  if (grad.numel() == 0 || p.ref.numel() == 0) return {at::zeros_like(p.ref), at::zeros_like(p.src)};

  auto stream = c10::cuda::getCurrentCUDAStream();
  const int64_t HW = s.H * s.W;
  at::Tensor grad_ref, grad_src;
  if (mode == kConcat) {
    grad_ref = at::empty_like(p.ref);
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::ScalarType::Half, at::ScalarType::BFloat16, ref.scalar_type(),
        "plane_sweep_volume_backward_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          ref_grad_concat_kernel<scalar_t, acc_t><<<blocks_for(s.B * s.C * HW), kThreads, 0, stream>>>(
              grad.const_data_ptr<scalar_t>(), grad_ref.mutable_data_ptr<scalar_t>(), s);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
    grad_src = src_gradient<kConcat>(p, grad);
  } else if (mode == kWarp) {
    grad_ref = at::zeros_like(p.ref);
    grad_src = src_gradient<kWarp>(p, grad);
  } else {
    grad_ref = at::empty_like(p.ref);
    const int64_t n = s.B * ((s.C + kChannels - 1) / kChannels) * HW;
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::ScalarType::Half, at::ScalarType::BFloat16, ref.scalar_type(),
        "plane_sweep_volume_backward_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          ref_grad_correlation_kernel<scalar_t, acc_t><<<blocks_for(n), kThreads, 0, stream>>>(
              grad.const_data_ptr<scalar_t>(), p.src.const_data_ptr<scalar_t>(), cameras_of<acc_t>(p),
              p.depths.const_data_ptr<acc_t>(), grad_ref.mutable_data_ptr<scalar_t>(), s);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
    grad_src = src_gradient<kCorrelation>(p, grad);
  }
  return {grad_ref, grad_src};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_IMPL(nassd, CUDA, m) {
  m.impl("plane_sweep_volume", &nassd::plane_sweep_volume_cuda);
  m.impl("_plane_sweep_volume_backward", &nassd::plane_sweep_volume_backward_cuda);
}

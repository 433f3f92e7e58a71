#pragma once
// Shared by the CPU and CUDA kernels of nassd::plane_sweep_volume.
#include <ATen/ATen.h>

namespace nassd {

enum PlaneSweepMode : int64_t { kConcat = 0, kWarp = 1, kCorrelation = 2 };

// (B,12) in `opmath`: the row-major 3x3 M = K_src R K_ref^-1 followed by m = K_src t, so that a
// reference pixel (u,v) at inverse depth w lands at q = M (u,v,1) + w m in the source image,
// (x, y) = (q0/q2, q1/q2), in front of the source camera iff q2 > 0.
at::Tensor plane_sweep_projection(const at::Tensor& K_ref, const at::Tensor& K_src,
                                  const at::Tensor& src_T_ref, at::ScalarType opmath);

int64_t plane_sweep_mode(c10::string_view mode);

void check_plane_sweep_inputs(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& K_ref,
                              const at::Tensor& K_src, const at::Tensor& src_T_ref,
                              const at::Tensor& depths, int64_t mode, int64_t groups);

}  // namespace nassd

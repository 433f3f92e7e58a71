#pragma once
// Shared by the CPU and CUDA kernels of nassd::soft_argmin_depth: the input checks and the
// bilinear taps of the upsampling (DESIGN §3.5, the pixel convention of upsample_to_image).
#include <ATen/ATen.h>
#include <c10/macros/Macros.h>

#include <cstdint>

namespace nassd {

// Checks cost (B,1,D,h,w) and depths (B,D) and returns D.
int64_t check_soft_argmin_inputs(const at::Tensor& cost, const at::Tensor& depths, int64_t factor);

// The expected inverse depth is clamped at this fraction of the smallest finite plane's.
constexpr double kSoftArgminFloor = 1e-2;

// Image pixel V reads the feature map at V / factor (feature pixel i sits on image pixel
// factor * i); beyond the last feature pixel the border is repeated. Along one axis: the lower
// tap i0 with weight 1 - t, the upper tap i1 = min(i0 + 1, n - 1) with weight t.
template <typename T>
struct Tap {
  int64_t i0, i1;
  T t;
};

template <typename T>
C10_HOST_DEVICE inline Tap<T> upsample_tap(int64_t V, int64_t factor, int64_t n) {
  const int64_t i0 = V / factor;
  return Tap<T>{i0, i0 + 1 < n ? i0 + 1 : n - 1, T(V - i0 * factor) / T(factor)};
}

}  // namespace nassd

// Schema of nassd::soft_argmin_depth (DPSNet's soft-argmin at image resolution: per-plane
// bilinear upsampling, softmax over planes, depth = 1 / E[1/z]) and of its backward op.
#include "ops/soft_argmin_depth.h"

#include <torch/library.h>

namespace nassd {

int64_t check_soft_argmin_inputs(const at::Tensor& cost, const at::Tensor& depths, int64_t factor) {
  TORCH_CHECK(cost.dim() == 5 && cost.size(1) == 1,
              "soft_argmin_depth: cost must be (B,1,D,h,w), got ", cost.sizes());
  TORCH_CHECK(at::isFloatingType(cost.scalar_type()),
              "soft_argmin_depth: cost must be floating point, got ", cost.scalar_type());
  TORCH_CHECK(depths.dim() == 2 && depths.size(0) == cost.size(0) && depths.size(1) == cost.size(2),
              "soft_argmin_depth: depths must be (B,D) = (", cost.size(0), ",", cost.size(2),
              ") for cost ", cost.sizes(), ", got ", depths.sizes());
  TORCH_CHECK(at::isFloatingType(depths.scalar_type()),
              "soft_argmin_depth: depths must be floating point, got ", depths.scalar_type());
  TORCH_CHECK(depths.device() == cost.device(), "soft_argmin_depth: depths is on ",
              depths.device(), " but cost is on ", cost.device());
  TORCH_CHECK(factor >= 1, "soft_argmin_depth: factor must be >= 1, got ", factor);
  return cost.size(2);
}

}  // namespace nassd

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  // The depth is float32 (float64 for float64 cost). Gradients flow to cost; depths get none.
  m.def("soft_argmin_depth(Tensor cost, Tensor depths, int factor) -> Tensor");
  m.def("_soft_argmin_depth_backward(Tensor grad, Tensor cost, Tensor depths, int factor) -> Tensor");
}

// Schema of nassd::depth_normal_consistency (the paper's L_c, eq. 3-4) and of its backward op.
#include "ops/depth_normal_consistency.h"

#include <torch/library.h>

namespace nassd {

int64_t consistency_reduction(c10::string_view reduction) {
  if (reduction == "none") return kReduceNone;
  if (reduction == "mean") return kReduceMean;
  if (reduction == "sum") return kReduceSum;
  TORCH_CHECK(false, "depth_normal_consistency: reduction must be 'mean', 'sum' or 'none', got '",
              std::string(reduction), "'");
}

void check_consistency_inputs(const at::Tensor& depth, const at::Tensor& normal,
                              const at::Tensor& K, const c10::optional<at::Tensor>& mask) {
  TORCH_CHECK(depth.dim() == 4 && depth.size(1) == 1,
              "depth_normal_consistency: depth must be (B,1,H,W), got ", depth.sizes());
  TORCH_CHECK(normal.dim() == 4 && normal.size(0) == depth.size(0) && normal.size(1) == 3 &&
                  normal.size(2) == depth.size(2) && normal.size(3) == depth.size(3),
              "depth_normal_consistency: normal must be (B,3,H,W) matching depth ", depth.sizes(),
              ", got ", normal.sizes());
  TORCH_CHECK(K.dim() == 3 && K.size(0) == depth.size(0) && K.size(1) == 3 && K.size(2) == 3,
              "depth_normal_consistency: K must be (B,3,3), got ", K.sizes());
  TORCH_CHECK(at::isFloatingType(depth.scalar_type()),
              "depth_normal_consistency: depth must be floating point, got ", depth.scalar_type());
  TORCH_CHECK(normal.scalar_type() == depth.scalar_type(), "depth_normal_consistency: normal dtype ",
              normal.scalar_type(), " differs from depth dtype ", depth.scalar_type());
  TORCH_CHECK(normal.device() == depth.device() && K.device() == depth.device(),
              "depth_normal_consistency: depth, normal and K must be on one device");
  if (mask.has_value()) {
    const auto& mk = *mask;
    TORCH_CHECK(mk.dim() == 4 && mk.size(0) == depth.size(0) && mk.size(1) == 1 &&
                    mk.size(2) == depth.size(2) && mk.size(3) == depth.size(3),
                "depth_normal_consistency: mask must be (B,1,H,W) matching depth, got ", mk.sizes());
    TORCH_CHECK(mk.device() == depth.device(), "depth_normal_consistency: mask must be on ",
                depth.device(), ", got ", mk.device());
  }
}

}  // namespace nassd

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  // Gradients flow to depth and normal; K and mask get none.
  m.def("depth_normal_consistency(Tensor depth, Tensor normal, Tensor K, Tensor? mask=None, "
        "float beta=1.0, float scale=100.0, float eps=1e-3, str reduction=\"mean\") -> Tensor");
  m.def("_depth_normal_consistency_backward(Tensor grad, Tensor depth, Tensor normal, Tensor K, "
        "Tensor? mask, float beta, float scale, float eps, str reduction) -> (Tensor, Tensor)");
}

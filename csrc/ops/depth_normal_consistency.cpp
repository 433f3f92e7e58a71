// Schema of nassd::depth_normal_consistency (the paper's L_c, eq. 3-4), of its forward-with-count
// and backward ops, and its autograd kernel (in C++: no Python in the backward). The forward saves
// the count of valid pairs that the backward of "mean" divides by.
#include "ops/depth_normal_consistency.h"

#include <torch/csrc/autograd/custom_function.h>
#include <torch/library.h>

#include <string>
#include <tuple>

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
  TORCH_CHECK(normal.device() == depth.device(), "depth_normal_consistency: normal is on ",
              normal.device(), " but depth is on ", depth.device());
  TORCH_CHECK(K.device() == depth.device(), "depth_normal_consistency: K is on ", K.device(),
              " but depth is on ", depth.device());
  if (mask.has_value()) {
    const auto& mk = *mask;
    TORCH_CHECK(mk.dim() == 4 && mk.size(0) == depth.size(0) && mk.size(1) == 1 &&
                    mk.size(2) == depth.size(2) && mk.size(3) == depth.size(3),
                "depth_normal_consistency: mask must be (B,1,H,W) matching depth, got ", mk.sizes());
    TORCH_CHECK(mk.device() == depth.device(), "depth_normal_consistency: mask is on ",
                mk.device(), " but depth is on ", depth.device());
  }
}

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

using ForwardSignature = std::tuple<at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, const c10::optional<at::Tensor>&,
    double, double, double, c10::string_view);
using BackwardSignature = std::tuple<at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
    const c10::optional<at::Tensor>&, const at::Tensor&, double, double, double, c10::string_view);

class ConsistencyFunction : public torch::autograd::Function<ConsistencyFunction> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& depth, const at::Tensor& normal,
                            const at::Tensor& K, const c10::optional<at::Tensor>& mask,
                            double beta, double scale, double eps, c10::string_view reduction) {
    static auto op = c10::Dispatcher::singleton()
                         .findSchemaOrThrow("nassd::_depth_normal_consistency_forward", "")
                         .typed<ForwardSignature>();
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    auto [loss, count] = op.call(depth, normal, K, mask, beta, scale, eps, reduction);
    ctx->save_for_backward({depth, normal, K, mask.value_or(at::Tensor()), count});
    ctx->saved_data["beta"] = beta;
    ctx->saved_data["scale"] = scale;
    ctx->saved_data["eps"] = eps;
    ctx->saved_data["reduction"] = std::string(reduction);
    return loss;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = c10::Dispatcher::singleton()
                         .findSchemaOrThrow("nassd::_depth_normal_consistency_backward", "")
                         .typed<BackwardSignature>();
    // Gradients to depth and normal; K, mask and the parameters get none.
    variable_list result(8);
    if (!grads[0].defined()) return result;
    const auto saved = ctx->get_saved_variables();
    const c10::optional<at::Tensor> mask =
        saved[3].defined() ? c10::optional<at::Tensor>(saved[3]) : c10::nullopt;
    const std::string reduction = ctx->saved_data["reduction"].toStringRef();
    auto [grad_depth, grad_normal] =
        op.call(grads[0].contiguous(), saved[0], saved[1], saved[2], mask, saved[4],
                ctx->saved_data["beta"].toDouble(), ctx->saved_data["scale"].toDouble(),
                ctx->saved_data["eps"].toDouble(), reduction);
    result[0] = grad_depth;
    result[1] = grad_normal;
    return result;
  }
};

at::Tensor depth_normal_consistency_autograd(const at::Tensor& depth, const at::Tensor& normal,
                                             const at::Tensor& K,
                                             const c10::optional<at::Tensor>& mask, double beta,
                                             double scale, double eps, c10::string_view reduction) {
  return ConsistencyFunction::apply(depth, normal, K, mask, beta, scale, eps, reduction);
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  // Gradients flow to depth and normal; K and mask get none.
  m.def("depth_normal_consistency(Tensor depth, Tensor normal, Tensor K, Tensor? mask=None, "
        "float beta=1.0, float scale=100.0, float eps=1e-3, str reduction=\"mean\") -> Tensor");
  // The loss and the number of valid (pixel, component) pairs, an int64 scalar (0 for "none").
  m.def("_depth_normal_consistency_forward(Tensor depth, Tensor normal, Tensor K, Tensor? mask, "
        "float beta, float scale, float eps, str reduction) -> (Tensor, Tensor)");
  m.def("_depth_normal_consistency_backward(Tensor grad, Tensor depth, Tensor normal, Tensor K, "
        "Tensor? mask, Tensor count, float beta, float scale, float eps, str reduction) -> "
        "(Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(nassd, Autograd, m) {
  m.impl("depth_normal_consistency", &nassd::depth_normal_consistency_autograd);
}

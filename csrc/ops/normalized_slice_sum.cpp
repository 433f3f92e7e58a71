// Schema of nassd::normalized_slice_sum, y = s / max(|s|, eps) with s = sum_S x (NNet's last step),
// of its backward op, and its autograd kernel (in C++: no Python in the backward).
// The gradient of x is the same for every slice: the backward op writes it once, (B,1,C,H,W), and
// returns it expanded over S (a stride-0 view, like the reference's gradient through sum(1)).
#include <torch/csrc/autograd/custom_function.h>
#include <torch/library.h>

namespace nassd {
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

class NormalizedSliceSumFunction : public torch::autograd::Function<NormalizedSliceSumFunction> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x, double eps) {
    static auto op = c10::Dispatcher::singleton()
                         .findSchemaOrThrow("nassd::normalized_slice_sum", "")
                         .typed<at::Tensor(const at::Tensor&, double)>();
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    ctx->save_for_backward({x});
    ctx->saved_data["eps"] = eps;
    return op.call(x, eps);
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = c10::Dispatcher::singleton()
                         .findSchemaOrThrow("nassd::_normalized_slice_sum_backward", "")
                         .typed<at::Tensor(const at::Tensor&, const at::Tensor&, double)>();
    if (!grads[0].defined()) return {at::Tensor(), at::Tensor()};
    const auto saved = ctx->get_saved_variables();
    return {op.call(grads[0].contiguous(), saved[0], ctx->saved_data["eps"].toDouble()),
            at::Tensor()};
  }
};

at::Tensor normalized_slice_sum_autograd(const at::Tensor& x, double eps) {
  return NormalizedSliceSumFunction::apply(x, eps);
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  m.def("normalized_slice_sum(Tensor x, float eps=1e-12) -> Tensor");
  m.def("_normalized_slice_sum_backward(Tensor grad, Tensor x, float eps) -> Tensor");
}

TORCH_LIBRARY_IMPL(nassd, Autograd, m) {
  m.impl("normalized_slice_sum", &nassd::normalized_slice_sum_autograd);
}

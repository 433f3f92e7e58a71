// nassd::slice_net: one 2D network on every depth slice of a volume (NNet, DPSNet's context
// aggregation), reduced over slices. Built from ATen convolutions, so one implementation serves
// CPU and CUDA (CompositeExplicitAutograd); its own backward op recomputes each chunk of slices
// instead of keeping every slice's activations.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/OpMathType.h>
#include <torch/library.h>

#include <vector>

namespace nassd {
namespace {

enum SliceReduce { kSliceSum, kSliceNormalizedSum, kSliceNone };

// Matches the default eps of nassd::normalized_slice_sum (and of F.normalize).
constexpr double kNormalizeEps = 1e-12;

int64_t slice_reduce(c10::string_view reduce) {
  if (reduce == "sum") return kSliceSum;
  if (reduce == "normalized_sum") return kSliceNormalizedSum;
  if (reduce == "none") return kSliceNone;
  TORCH_CHECK(false, "slice_net: reduce must be 'sum', 'normalized_sum' or 'none', got '",
              std::string(reduce), "'");
}

void check_slice_net_inputs(const at::Tensor& volume, at::TensorList weights,
                            at::IntArrayRef dilations, const c10::optional<at::Tensor>& shared,
                            double negative_slope, int64_t chunk) {
  TORCH_CHECK(volume.dim() == 5, "slice_net: volume must be (B,C,S,H,W), got ", volume.sizes());
  TORCH_CHECK(!weights.empty() && weights.size() == dilations.size(),
              "slice_net: weights and dilations must be non-empty and of equal length");
  TORCH_CHECK(chunk >= 1, "slice_net: chunk must be >= 1, got ", chunk);
  // Backward recovers the LeakyReLU's sign from its output, which needs a slope >= 0.
  TORCH_CHECK(negative_slope >= 0, "slice_net: negative_slope must be >= 0, got ", negative_slope);
  int64_t cin = volume.size(1);
  if (shared.has_value()) {
    TORCH_CHECK(shared->dim() == 4 && shared->size(0) == volume.size(0) &&
                    shared->size(2) == volume.size(3) && shared->size(3) == volume.size(4),
                "slice_net: shared must be (B,Cs,H,W) matching volume ", volume.sizes(), ", got ",
                shared->sizes());
    TORCH_CHECK(shared->device() == volume.device(), "slice_net: shared is on ",
                shared->device(), " but volume is on ", volume.device());
    cin += shared->size(1);
  }
  for (size_t i = 0; i < weights.size(); ++i) {
    TORCH_CHECK(weights[i].dim() == 4 && weights[i].size(1) == cin && weights[i].size(2) == 3 &&
                    weights[i].size(3) == 3,
                "slice_net: weights[", i, "] must be (Cout,", cin, ",3,3), got ", weights[i].sizes());
    TORCH_CHECK(weights[i].device() == volume.device(), "slice_net: weights[", i, "] is on ",
                weights[i].device(), " but volume is on ", volume.device());
    TORCH_CHECK(dilations[i] >= 1, "slice_net: dilations[", i, "] must be >= 1");
    cin = weights[i].size(0);
  }
}

// The layout of the slices folded into the batch: channels-last (NHWC) when the first layer's
// weights are stored so, which makes the convolutions pick their channels-last kernels (cuDNN's
// tensor-core kernels, oneDNN's blocked ones) without a layout conversion per layer.
at::MemoryFormat slice_layout(at::TensorList weights) {
  return weights[0].suggest_memory_format() == at::MemoryFormat::ChannelsLast
             ? at::MemoryFormat::ChannelsLast
             : at::MemoryFormat::Contiguous;
}

// A (B,k,C,H,W) view as a (B*k,C,H,W) tensor of the given layout (one copy).
at::Tensor fold_slices(const at::Tensor& view, at::MemoryFormat layout) {
  const auto B = view.size(0), k = view.size(1);
  auto out = at::empty({B * k, view.size(2), view.size(3), view.size(4)},
                       view.options().memory_format(layout));
  out.view(view.sizes()).copy_(view);  // splitting the outer dimension is a view in either layout
  return out;
}

// Slices [s0, s0+k) folded into the batch, with `shared` in front: (B*k, Cs+C, H, W).
at::Tensor chunk_input(const at::Tensor& volume, const c10::optional<at::Tensor>& shared,
                       int64_t s0, int64_t k, at::MemoryFormat layout) {
  const auto B = volume.size(0), C = volume.size(1), H = volume.size(3), W = volume.size(4);
  auto x = volume.narrow(2, s0, k).transpose(1, 2);  // (B,k,C,H,W)
  if (!shared.has_value()) return fold_slices(x, layout);
  const auto Cs = shared->size(1);
  auto out = at::empty({B * k, Cs + C, H, W}, volume.options().memory_format(layout));
  auto parts = out.view({B, k, Cs + C, H, W});
  parts.narrow(2, 0, Cs).copy_(shared->unsqueeze(1).expand({B, k, Cs, H, W}));
  parts.narrow(2, Cs, C).copy_(x);
  return out;
}

// conv3x3(dilation d, padding d, no bias) -> LeakyReLU for every layer. When `acts` is given it
// receives the input of every layer and the final output (what backward needs).
at::Tensor run_layers(at::Tensor x, at::TensorList weights, at::IntArrayRef dilations,
                      double slope, std::vector<at::Tensor>* acts) {
  for (size_t i = 0; i < weights.size(); ++i) {
    if (acts) acts->push_back(x);
    const int64_t d = dilations[i];
    x = at::leaky_relu(at::conv2d(x, weights[i], {}, 1, d, d), slope);
  }
  if (acts) acts->push_back(x);
  return x;
}

const c10::TypedOperatorHandle<at::Tensor(const at::Tensor&, double)>& normalized_slice_sum_op() {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("nassd::normalized_slice_sum", "")
                       .typed<at::Tensor(const at::Tensor&, double)>();
  return op;
}

const c10::TypedOperatorHandle<at::Tensor(const at::Tensor&, const at::Tensor&, double)>&
normalized_slice_sum_backward_op() {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("nassd::_normalized_slice_sum_backward", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&, double)>();
  return op;
}

// Sum over all slices of the network's output, chunk by chunk: (B,Cout,H,W).
at::Tensor slice_sum(const at::Tensor& volume, at::TensorList weights, at::IntArrayRef dilations,
                     const c10::optional<at::Tensor>& shared, double slope, int64_t chunk) {
  const auto B = volume.size(0), S = volume.size(2), H = volume.size(3), W = volume.size(4);
  const auto Cout = weights.back().size(0);
  auto acc = at::zeros({B, Cout, H, W}, volume.options().dtype(at::toOpMathType(volume.scalar_type())));
  for (int64_t s0 = 0; s0 < S; s0 += chunk) {
    const auto k = std::min(chunk, S - s0);
    auto y = run_layers(chunk_input(volume, shared, s0, k, slice_layout(weights)), weights,
                        dilations, slope, nullptr);
    acc.add_(y.view({B, k, Cout, H, W}).sum(1, false, acc.scalar_type()));
  }
  return acc.to(volume.scalar_type());
}

at::Tensor slice_net(const at::Tensor& volume, at::TensorList weights, at::IntArrayRef dilations,
                     const c10::optional<at::Tensor>& shared, double negative_slope,
                     c10::string_view reduce, int64_t chunk) {
  check_slice_net_inputs(volume, weights, dilations, shared, negative_slope, chunk);
  const auto mode = slice_reduce(reduce);
  const auto B = volume.size(0), S = volume.size(2), H = volume.size(3), W = volume.size(4);
  const auto Cout = weights.back().size(0);
  if (mode == kSliceNone) {
    auto out = at::empty({B, Cout, S, H, W}, volume.options());
    for (int64_t s0 = 0; s0 < S; s0 += chunk) {
      const auto k = std::min(chunk, S - s0);
      auto y = run_layers(chunk_input(volume, shared, s0, k, slice_layout(weights)), weights,
                          dilations, negative_slope, nullptr);
      out.narrow(2, s0, k).copy_(y.view({B, k, Cout, H, W}).transpose(1, 2));
    }
    return out;
  }
  auto sum = slice_sum(volume, weights, dilations, shared, negative_slope, chunk);
  if (mode == kSliceSum) return sum;
  return normalized_slice_sum_op().call(sum.unsqueeze(1), kNormalizeEps);
}

std::tuple<at::Tensor, std::vector<at::Tensor>, at::Tensor> slice_net_backward(
    const at::Tensor& grad, const at::Tensor& volume, at::TensorList weights,
    at::IntArrayRef dilations, const c10::optional<at::Tensor>& shared, double negative_slope,
    c10::string_view reduce, int64_t chunk) {
  check_slice_net_inputs(volume, weights, dilations, shared, negative_slope, chunk);
  const auto mode = slice_reduce(reduce);
  const auto B = volume.size(0), C = volume.size(1), S = volume.size(2);
  const auto H = volume.size(3), W = volume.size(4);
  const auto Cout = weights.back().size(0);
  const auto Cs = shared.has_value() ? shared->size(1) : 0;
  const auto opmath = at::toOpMathType(volume.scalar_type());

  // Gradient reaching every slice's output: the same map for the sums, its own slice for "none".
  at::Tensor grad_each;
  if (mode == kSliceSum) {
    grad_each = grad;
  } else if (mode == kSliceNormalizedSum) {
    auto sum = slice_sum(volume, weights, dilations, shared, negative_slope, chunk);
    grad_each = normalized_slice_sum_backward_op().call(grad, sum.unsqueeze(1), kNormalizeEps).squeeze(1);
  }

  auto grad_volume = at::empty_like(volume, at::MemoryFormat::Contiguous);
  // Each weight's gradient in the weight's own layout (autograd's layout contract: no copy).
  std::vector<at::Tensor> grad_weights;
  for (const auto& w : weights) grad_weights.push_back(at::zeros_like(w, w.options().dtype(opmath)));
  const auto layout = slice_layout(weights);
  auto grad_shared = shared.has_value()
                         ? at::zeros(shared->sizes(), shared->options().dtype(opmath))
                         : at::empty({0}, volume.options());

  for (int64_t s0 = 0; s0 < S; s0 += chunk) {
    const auto k = std::min(chunk, S - s0);
    std::vector<at::Tensor> acts;
    run_layers(chunk_input(volume, shared, s0, k, layout), weights, dilations, negative_slope, &acts);
    at::Tensor g = fold_slices(mode == kSliceNone ? grad.narrow(2, s0, k).transpose(1, 2)
                                                  : grad_each.unsqueeze(1).expand({B, k, Cout, H, W}),
                               layout);
    for (int64_t i = static_cast<int64_t>(weights.size()) - 1; i >= 0; --i) {
      const int64_t d = dilations[i];
      // The LeakyReLU's output acts[i+1] has the sign of its input (slope >= 0).
      auto g_pre = at::leaky_relu_backward(g, acts[i + 1], negative_slope, /*self_is_result=*/true);
      auto grads = at::convolution_backward(g_pre, acts[i], weights[i], c10::nullopt, {1, 1},
                                            {d, d}, {d, d}, false, {0, 0}, 1, {true, true, false});
      grad_weights[i].add_(std::get<1>(grads));
      g = std::get<0>(grads);
      acts[i + 1] = at::Tensor();  // release this layer's activation as soon as it is used
    }
    // g is the gradient of the chunk's input (B*k, Cs+C, H, W).
    grad_volume.narrow(2, s0, k)
        .copy_(g.narrow(1, Cs, C).reshape({B, k, C, H, W}).transpose(1, 2));
    if (shared.has_value()) {
      grad_shared.add_(g.narrow(1, 0, Cs).reshape({B, k, Cs, H, W}).sum(1, false, opmath));
    }
  }
  for (size_t i = 0; i < grad_weights.size(); ++i) {
    grad_weights[i] = grad_weights[i].to(weights[i].scalar_type());
  }
  if (shared.has_value()) grad_shared = grad_shared.to(shared->scalar_type());
  return {grad_volume, grad_weights, grad_shared};
}

}  // namespace
}  // namespace nassd

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  // chunk: slices folded into the batch at a time (the Python wrapper picks it when None).
  // No defaults: with a Tensor[] input, torch.library's autograd wrapper needs every argument
  // present to match backward's returns to the inputs (defaulted trailing ones are dropped).
  m.def("slice_net(Tensor volume, Tensor[] weights, int[] dilations, Tensor? shared, "
        "float negative_slope, str reduce, int chunk) -> Tensor");
  // grad_shared is an empty (0,) tensor when shared is None.
  m.def("_slice_net_backward(Tensor grad, Tensor volume, Tensor[] weights, int[] dilations, "
        "Tensor? shared, float negative_slope, str reduce, int chunk) -> (Tensor, Tensor[], Tensor)");
}

TORCH_LIBRARY_IMPL(nassd, CompositeExplicitAutograd, m) {
  m.impl("slice_net", &nassd::slice_net);
  m.impl("_slice_net_backward", &nassd::slice_net_backward);
}

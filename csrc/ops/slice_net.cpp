// Schema of nassd::slice_net and of its backward op.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  // chunk: slices folded into the batch at a time (the Python wrapper picks it when None).
  m.def("slice_net(Tensor volume, Tensor[] weights, int[] dilations, Tensor? shared=None, "
        "float negative_slope=0.1, str reduce=\"sum\", int chunk=1) -> Tensor");
  // grad_shared is an empty (0,) tensor when shared is None.
  m.def("_slice_net_backward(Tensor grad, Tensor volume, Tensor[] weights, int[] dilations, "
        "Tensor? shared, float negative_slope, str reduce, int chunk) -> (Tensor, Tensor[], Tensor)");
}

// Schema of nassd::normalized_slice_sum, y = s / max(|s|, eps) with s = sum_S x (NNet's last step),
// and of its backward op.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  m.def("normalized_slice_sum(Tensor x, float eps=1e-12) -> Tensor");
  m.def("_normalized_slice_sum_backward(Tensor grad, Tensor x, float eps) -> Tensor");
}

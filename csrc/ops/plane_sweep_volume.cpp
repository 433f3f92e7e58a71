// Schema of nassd::plane_sweep_volume and of its backward op, and the projection shared by the
// CPU and CUDA kernels.
#include "ops/plane_sweep_volume.h"

#include <torch/library.h>

#include <utility>

namespace nassd {

at::Tensor plane_sweep_projection(const at::Tensor& K_ref, const at::Tensor& K_src,
                                  const at::Tensor& src_T_ref, at::ScalarType opmath) {
  // A reference pixel p = (u, v, 1) at inverse depth w = 1/z is the point X_ref = K_ref^-1 p / w.
  // In the source camera, w * K_src (R X_ref + t) = M p + w m with M = K_src R K_ref^-1 and
  // m = K_src t: the homography of the plane plus a translation term that vanishes at infinity.
  // K_ref^-1 is taken in closed form for K = [[fx,0,cx],[0,fy,cy],[0,0,1]] (DESIGN §2).
  // Autocast must not touch these matmuls: the projection stays in opmath under autocast.
  c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::autocast_dispatch_keyset);
  auto Kr = K_ref.to(opmath);
  auto fx = Kr.select(1, 0).select(1, 0), fy = Kr.select(1, 1).select(1, 1);
  auto cx = Kr.select(1, 0).select(1, 2), cy = Kr.select(1, 1).select(1, 2);
  auto zero = at::zeros_like(fx), one = at::ones_like(fx);
  auto Kinv = at::stack({1 / fx, zero, -cx / fx, zero, 1 / fy, -cy / fy, zero, zero, one}, 1)
                  .view({-1, 3, 3});
  auto Ks = K_src.to(opmath);
  auto T = src_T_ref.to(opmath);
  auto R = T.narrow(1, 0, 3).narrow(2, 0, 3);
  auto t = T.narrow(1, 0, 3).narrow(2, 3, 1);
  auto M = at::matmul(at::matmul(Ks, R), Kinv);  // (B,3,3)
  auto m = at::matmul(Ks, t);                     // (B,3,1)
  return at::cat({M.reshape({-1, 9}), m.reshape({-1, 3})}, 1).contiguous();  // (B,12)
}

int64_t plane_sweep_mode(c10::string_view mode) {
  if (mode == "concat") return kConcat;
  if (mode == "warp") return kWarp;
  if (mode == "correlation") return kCorrelation;
  TORCH_CHECK(false, "plane_sweep_volume: mode must be 'concat', 'warp' or 'correlation', got '",
              std::string(mode), "'");
}

void check_plane_sweep_inputs(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& K_ref,
                              const at::Tensor& K_src, const at::Tensor& src_T_ref,
                              const at::Tensor& depths, int64_t mode, int64_t groups) {
  TORCH_CHECK(ref.dim() == 4, "plane_sweep_volume: ref must be (B,C,H,W), got ", ref.sizes());
  TORCH_CHECK(src.dim() == 4, "plane_sweep_volume: src must be (B,C,Hs,Ws), got ", src.sizes());
  const auto B = ref.size(0), C = ref.size(1);
  TORCH_CHECK(src.size(0) == B && src.size(1) == C,
              "plane_sweep_volume: src must have the batch and channels of ref ", ref.sizes(),
              ", got ", src.sizes());
  TORCH_CHECK(K_ref.dim() == 3 && K_ref.size(0) == B && K_ref.size(1) == 3 && K_ref.size(2) == 3,
              "plane_sweep_volume: K_ref must be (B,3,3), got ", K_ref.sizes());
  TORCH_CHECK(K_src.dim() == 3 && K_src.size(0) == B && K_src.size(1) == 3 && K_src.size(2) == 3,
              "plane_sweep_volume: K_src must be (B,3,3), got ", K_src.sizes());
  TORCH_CHECK(src_T_ref.dim() == 3 && src_T_ref.size(0) == B &&
                  (src_T_ref.size(1) == 3 || src_T_ref.size(1) == 4) && src_T_ref.size(2) == 4,
              "plane_sweep_volume: src_T_ref must be (B,4,4) or (B,3,4), got ", src_T_ref.sizes());
  TORCH_CHECK((depths.dim() == 2 && depths.size(0) == B) ||
                  (depths.dim() == 4 && depths.size(0) == B && depths.size(2) == ref.size(2) &&
                   depths.size(3) == ref.size(3)),
              "plane_sweep_volume: depths must be (B,D) or (B,D,H,W) with H,W of ref, got ",
              depths.sizes());
  TORCH_CHECK(src.scalar_type() == ref.scalar_type(), "plane_sweep_volume: src dtype ",
              src.scalar_type(), " differs from ref dtype ", ref.scalar_type());
  TORCH_CHECK(at::isFloatingType(ref.scalar_type()), "plane_sweep_volume: ref must be floating point");
  const std::pair<const char*, const at::Tensor*> others[] = {
      {"src", &src}, {"K_ref", &K_ref}, {"K_src", &K_src}, {"src_T_ref", &src_T_ref},
      {"depths", &depths}};
  for (const auto& [name, t] : others) {
    TORCH_CHECK(t->device() == ref.device(), "plane_sweep_volume: ", name, " is on ", t->device(),
                " but ref is on ", ref.device());
  }
  if (mode == kCorrelation) {
    TORCH_CHECK(groups >= 1 && C % groups == 0, "plane_sweep_volume: groups (", groups,
                ") must divide the channels C=", C);
  }
}

}  // namespace nassd

TORCH_LIBRARY_FRAGMENT(nassd, m) {
  // Gradients flow to ref and src only; K_ref, K_src, src_T_ref and depths get none.
  m.def("plane_sweep_volume(Tensor ref, Tensor src, Tensor K_ref, Tensor K_src, Tensor src_T_ref, "
        "Tensor depths, str mode=\"concat\", int groups=1) -> Tensor");
  m.def("_plane_sweep_volume_backward(Tensor grad, Tensor ref, Tensor src, Tensor K_ref, "
        "Tensor K_src, Tensor src_T_ref, Tensor depths, str mode, int groups) -> (Tensor, Tensor)");
}

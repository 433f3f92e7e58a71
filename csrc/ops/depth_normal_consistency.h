#pragma once
// Shared by the CPU and CUDA kernels of nassd::depth_normal_consistency.
#include <ATen/ATen.h>

namespace nassd {

enum ConsistencyReduction : int64_t { kReduceNone = 0, kReduceMean = 1, kReduceSum = 2 };

int64_t consistency_reduction(c10::string_view reduction);

void check_consistency_inputs(const at::Tensor& depth, const at::Tensor& normal,
                              const at::Tensor& K, const c10::optional<at::Tensor>& mask);

}  // namespace nassd

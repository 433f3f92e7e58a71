#pragma once
// Launch shapes shared by the CUDA kernels of the nassd ops: 1D grids walked by grid-stride loops.
// Only c10's CUDA headers: ATen/cuda/CUDAContext.h also pulls in cuBLAS and cuSPARSE headers, which
// a minimal toolkit (nvcc and the runtime) lacks.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdint>

namespace nassd {
namespace cuda {

constexpr int kThreads = 256;

// Multiprocessors of the current device (an attribute query: no synchronisation).
inline int multiprocessor_count() {
  int count = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&count, cudaDevAttrMultiProcessorCount,
                                        c10::cuda::current_device()));
  return count;
}

// Blocks for a grid-stride loop over n items: one item per thread up to a few waves of the device
// (32 blocks per multiprocessor), beyond that each thread takes several items.
inline unsigned int blocks_for(int64_t n, int threads = kThreads) {
  const int64_t needed = (n + threads - 1) / threads;
  const int64_t cap = int64_t{32} * multiprocessor_count();
  return static_cast<unsigned int>(std::max<int64_t>(1, std::min(needed, cap)));
}

__device__ __forceinline__ int64_t global_thread() {
  return int64_t{blockIdx.x} * blockDim.x + threadIdx.x;
}

__device__ __forceinline__ int64_t grid_stride() { return int64_t{gridDim.x} * blockDim.x; }

}  // namespace cuda
}  // namespace nassd

#pragma once
// A kernel that writes every byte of a fresh output of hundreds of MB (a cost volume) spends most
// of its time in first-touch page faults: torch's CPU allocator hands out fresh mmap'ed memory
// for large tensors, faulted in 4 KiB at a time (about 270 of the 350 ms of a 315 MB concat
// volume on a 2-core VM). Asking the kernel for transparent huge pages over the buffer first
// makes that one fault per 2 MiB. It is the advice torch's allocator gives itself under
// THP_MEM_ALLOC_ENABLE=1, given here to the outputs these kernels are about to fill. Linux only;
// elsewhere, or where THP is off ("never"), it does nothing.
#include <ATen/ATen.h>

#include <cstdint>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace nassd {

inline void advise_huge_pages(const at::Tensor& fresh) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  // Only buffers above glibc's largest mmap threshold (32 MiB), which are mappings of their
  // own: the advice goes when they are unmapped, never onto heap pages reused by others.
  if (fresh.nbytes() < (size_t(32) << 20)) return;
  const uintptr_t begin = reinterpret_cast<uintptr_t>(fresh.data_ptr());
  const uintptr_t end = begin + static_cast<uintptr_t>(fresh.nbytes());
  // Only the whole 2 MiB pages inside the buffer: a neighbouring allocation is not touched.
  const uintptr_t first = (begin + kHuge - 1) & ~(kHuge - 1), last = end & ~(kHuge - 1);
  if (last > first) madvise(reinterpret_cast<void*>(first), last - first, MADV_HUGEPAGE);
#else
  (void)fresh;
#endif
}

}  // namespace nassd

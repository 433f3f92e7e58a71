#pragma once
// NASSD_ISA_CLONES before a hot loop's function compiles it once per x86-64 level (AVX-512,
// AVX2 + FMA, and the SSE2 baseline) and lets the dynamic loader pick the widest one the machine
// runs (GCC/Clang target_clones through an ifunc). The extension itself stays baseline x86-64, as
// torch's wheels are; torch picks its own CPU kernels per machine the same way
// (torch.backends.cpu.get_cpu_capability()), so without this the references would run AVX-512
// code against our SSE2. Only functions marked so are cloned: code they inline is compiled with
// their ISA, code they call is not. Elsewhere (other compilers, architectures) it is empty.
#if defined(__x86_64__) && defined(__linux__) && defined(__GNUC__) && \
    (defined(__clang__) ? __clang_major__ >= 14 : __GNUC__ >= 11)
#define NASSD_ISA_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define NASSD_ISA_CLONES
#endif

// The Python module nassd_ext._C. Loading it registers the nassd ops with the dispatcher (static
// initialisers in csrc/ops); the module itself only reports how it was built. It passes no tensors
// through pybind11, so it needs neither libtorch_python nor torch's setuptools helper.
#include <pybind11/pybind11.h>

#include <ATen/Parallel.h>
#include <ATen/Version.h>

namespace py = pybind11;

namespace {

py::dict build_info() {
  py::dict info;
  info["version"] = NASSD_VERSION;
  info["torch_version"] = NASSD_BUILD_TORCH_VERSION;
#ifdef NASSD_WITH_CUDA
  info["with_cuda"] = true;
  info["cuda_version"] = NASSD_CUDA_VERSION;
#else
  info["with_cuda"] = false;
  info["cuda_version"] = py::none();
#endif
#ifdef _OPENMP
  info["with_openmp"] = true;
#else
  info["with_openmp"] = false;
#endif
  info["parallel_info"] = at::get_parallel_info();
  return info;
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "nassd C++/CUDA ops (registered as torch.ops.nassd.*)";
  m.def("build_info", &build_info, "How this extension was built: version, with_cuda, cuda_version, ...");
}

cmake_minimum_required(VERSION 3.18)
project(nassd LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python COMPONENTS Interpreter Development.Module REQUIRED)

# Ask the torch that will run the code where it lives and whether it was built with CUDA.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import torch, pybind11; print(torch.utils.cmake_prefix_path); print(torch.version.cuda or ''); print(torch.__version__); print(pybind11.get_cmake_dir())"
  OUTPUT_VARIABLE _nassd_torch_info OUTPUT_STRIP_TRAILING_WHITESPACE RESULT_VARIABLE _nassd_rc)
if(NOT _nassd_rc EQUAL 0)
  message(FATAL_ERROR "nassd: `import torch, pybind11` failed for ${Python_EXECUTABLE}; "
                      "install torch and pybind11 first and build with --no-build-isolation")
endif()
string(REPLACE "\n" ";" _nassd_torch_info "${_nassd_torch_info}")
list(GET _nassd_torch_info 0 NASSD_TORCH_PREFIX)
list(GET _nassd_torch_info 1 NASSD_TORCH_CUDA)
list(GET _nassd_torch_info 2 NASSD_TORCH_VERSION)
list(GET _nassd_torch_info 3 NASSD_PYBIND11_DIR)
list(APPEND CMAKE_PREFIX_PATH "${NASSD_TORCH_PREFIX}")
set(pybind11_DIR "${NASSD_PYBIND11_DIR}" CACHE PATH "pybind11 CMake config")

# CUDA is built when torch has it and a toolkit is found; NASSD_WITH_CUDA=0/1 forces the choice.
set(NASSD_WITH_CUDA "AUTO" CACHE STRING "Build the CUDA kernels: AUTO, 0 or 1")
if(DEFINED ENV{NASSD_WITH_CUDA} AND NOT "$ENV{NASSD_WITH_CUDA}" STREQUAL "")
  set(NASSD_WITH_CUDA "$ENV{NASSD_WITH_CUDA}")
endif()
include(CheckLanguage)
set(_nassd_cuda OFF)
if(NOT NASSD_WITH_CUDA STREQUAL "0")
  if(NASSD_TORCH_CUDA STREQUAL "")
    set(_nassd_reason "the installed torch ${NASSD_TORCH_VERSION} is a CPU build")
  else()
    check_language(CUDA)
    if(CMAKE_CUDA_COMPILER)
      set(_nassd_cuda ON)
    else()
      set(_nassd_reason "no CUDA toolkit (nvcc) was found")
    endif()
  endif()
  if(NASSD_WITH_CUDA STREQUAL "1" AND NOT _nassd_cuda)
    message(FATAL_ERROR "nassd: NASSD_WITH_CUDA=1 but ${_nassd_reason}")
  endif()
  if(NOT _nassd_cuda)
    message(STATUS "nassd: building CPU-only: ${_nassd_reason}")
  endif()
endif()

if(_nassd_cuda)
  # Architectures: CMAKE_CUDA_ARCHITECTURES if given, else TORCH_CUDA_ARCH_LIST ("9.0;8.0+PTX"),
  # else the GPU of this machine. TorchConfig rewrites both the list and CMAKE_CUDA_FLAGS, so the
  # choice is saved here and put back after find_package(Torch).
  if(NOT CMAKE_CUDA_ARCHITECTURES)
    if(DEFINED ENV{TORCH_CUDA_ARCH_LIST} AND NOT "$ENV{TORCH_CUDA_ARCH_LIST}" STREQUAL "")
      string(REPLACE " " ";" _archs "$ENV{TORCH_CUDA_ARCH_LIST}")
      set(CMAKE_CUDA_ARCHITECTURES "")
      foreach(_a IN LISTS _archs)
        string(REPLACE "+PTX" "" _n "${_a}")
        string(REPLACE "." "" _n "${_n}")
        if(_a MATCHES "\\+PTX")
          list(APPEND CMAKE_CUDA_ARCHITECTURES "${_n}-real" "${_n}-virtual")
        else()
          list(APPEND CMAKE_CUDA_ARCHITECTURES "${_n}-real")
        endif()
      endforeach()
    else()
      set(CMAKE_CUDA_ARCHITECTURES native)
    endif()
  endif()
  enable_language(CUDA)
  set(_nassd_cuda_archs "${CMAKE_CUDA_ARCHITECTURES}")
  set(_nassd_cuda_flags "${CMAKE_CUDA_FLAGS}")
  # Caffe2's cuda.cmake warns about a set CMAKE_CUDA_ARCHITECTURES, sets it OFF and appends its own
  # -gencode flags (from TORCH_CUDA_ARCH_LIST or a default list) to CMAKE_CUDA_FLAGS.
  unset(CMAKE_CUDA_ARCHITECTURES)
endif()

find_package(Torch REQUIRED CONFIG)
find_package(pybind11 CONFIG REQUIRED)

if(_nassd_cuda)
  # TorchConfig links NVRTC, which these kernels do not use; a toolkit without it (a minimal
  # nvcc + cudart install) leaves CUDA_nvrtc_LIBRARY-NOTFOUND in the list and stops generation.
  list(FILTER TORCH_LIBRARIES EXCLUDE REGEX "-NOTFOUND$")
  set(CMAKE_CUDA_ARCHITECTURES "${_nassd_cuda_archs}")
  set(CMAKE_CUDA_FLAGS "${_nassd_cuda_flags} --expt-relaxed-constexpr -lineinfo")
  message(STATUS "nassd: building CUDA kernels for ${CMAKE_CUDA_ARCHITECTURES}")
endif()

file(GLOB NASSD_SOURCES CONFIGURE_DEPENDS csrc/module.cpp csrc/ops/*.cpp csrc/ops/cpu/*.cpp)
if(_nassd_cuda)
  file(GLOB NASSD_CUDA_SOURCES CONFIGURE_DEPENDS csrc/ops/cuda/*.cu)
  list(APPEND NASSD_SOURCES ${NASSD_CUDA_SOURCES})
endif()

# The module passes no tensors through pybind11 (the ops go through the dispatcher), so it needs
# no libtorch_python.
pybind11_add_module(_C MODULE ${NASSD_SOURCES})
target_include_directories(_C PRIVATE csrc)
# Compile with the C++ standard torch's headers ask for (TorchConfig records it on the torch target:
# 20 for torch 2.13 and 2.14, whose headers use `requires`), never below 17.
get_target_property(_nassd_torch_std torch CXX_STANDARD)
if(NOT _nassd_torch_std OR _nassd_torch_std LESS 17)
  set(_nassd_torch_std 17)
endif()
set_target_properties(_C PROPERTIES CXX_STANDARD ${_nassd_torch_std} CUDA_STANDARD ${_nassd_torch_std}
                                    CUDA_STANDARD_REQUIRED ON)
target_link_libraries(_C PRIVATE ${TORCH_LIBRARIES})
# The CPU kernels' branch-free loops (a select on a float comparison) vectorise only when the
# compiler may assume that comparisons do not trap; the extension never unmasks FP exceptions.
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(_C PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-fno-trapping-math>)
endif()
find_package(OpenMP)
if(OpenMP_CXX_FOUND)
  target_link_libraries(_C PRIVATE OpenMP::OpenMP_CXX)
endif()
if(_nassd_cuda)
  target_compile_definitions(_C PRIVATE NASSD_WITH_CUDA=1)
  set(_nassd_cuda_version "${CMAKE_CUDA_COMPILER_VERSION}")
else()
  set(_nassd_cuda_version "")
endif()
if(DEFINED SKBUILD_PROJECT_VERSION)
  set(NASSD_VERSION_STRING "${SKBUILD_PROJECT_VERSION}")
else()
  set(NASSD_VERSION_STRING "dev")
endif()
target_compile_definitions(_C PRIVATE
  NASSD_VERSION="${NASSD_VERSION_STRING}"
  NASSD_BUILD_TORCH_VERSION="${NASSD_TORCH_VERSION}"
  NASSD_CUDA_VERSION="${_nassd_cuda_version}")

install(TARGETS _C LIBRARY DESTINATION nassd_ext)
# The shipped model travels inside the wheel, beside the package that looks for it
# (python/nassd/shipped.py); a source tree reads it from models/.
install(FILES models/nassd_synthetic_bf16.pt DESTINATION nassd/weights OPTIONAL)

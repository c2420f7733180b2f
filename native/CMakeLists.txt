# The native core: a C++17 library usable on its own (target p35p::core),
# its C++ tests/benchmark, and (when built from Python) the nanobind module.
cmake_minimum_required(VERSION 3.18)
project(p35p_native LANGUAGES CXX)

option(P35P_BUILD_TESTS "Build the C++ test and benchmark executables" ON)
option(P35P_BUILD_PYTHON "Build the nanobind extension module" OFF)
option(P35P_SANITIZE "Build with AddressSanitizer + UndefinedBehaviorSanitizer" OFF)
option(P35P_MARCH_NATIVE "Optimise for the build machine (not portable)" OFF)

# The vector fast path. The solver's arithmetic (solve_working_frame in
# src/solvers/p35p.cc, with the root finder of src/math/ inlined) is compiled
# twice when the compiler is GCC targeting x86-64 Linux: for x86-64-v3 (AVX2,
# FMA, BMI2: Intel Haswell / AMD Zen and later) and for baseline x86-64, and
# the loader picks the version the CPU can run (target_clones, an ifunc of
# glibc). Every other setup (Clang, MSVC, macOS, ARM, ...) builds the portable
# version only: the same code and results, on the target's baseline vector
# registers, slower (figures in docs/benchmarks.md). P35P_MARCH_NATIVE=ON
# compiles everything for the build machine instead (any compiler), for a
# binary that runs only on CPUs like it.

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "" FORCE)
endif()
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(CMAKE_CXX_FLAGS_RELEASE "-O3 -DNDEBUG")

# Eigen: the cmeel-eigen wheel (build requirement) provides a CMake config.
if(NOT Eigen3_DIR)
  find_package(Python 3.9 COMPONENTS Interpreter QUIET)
  if(Python_Interpreter_FOUND)
    execute_process(
      COMMAND "${Python_EXECUTABLE}" -c "import cmeel; print(cmeel.__path__[0] + '.prefix')"
      OUTPUT_VARIABLE P35P_CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET)
    if(P35P_CMEEL_PREFIX)
      list(APPEND CMAKE_PREFIX_PATH "${P35P_CMEEL_PREFIX}")
    endif()
  endif()
endif()
find_package(Eigen3 3.4 REQUIRED NO_MODULE)

set(P35P_EXTRA_FLAGS "")
if(P35P_MARCH_NATIVE)
  list(APPEND P35P_EXTRA_FLAGS -march=native)
endif()
if(P35P_SANITIZE)
  list(APPEND P35P_EXTRA_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g)
  add_link_options(-fsanitize=address,undefined)
endif()

add_library(p35p_core STATIC
  src/solvers/p35p.cc
  src/estimators/refine_pose_focal.cc
  src/estimators/pose_focal_ransac.cc
)
add_library(p35p::core ALIAS p35p_core)
target_include_directories(p35p_core
  PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(p35p_core PUBLIC Eigen3::Eigen)
target_compile_options(p35p_core PRIVATE -Wall -Wextra ${P35P_EXTRA_FLAGS})
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  # The solver's vector values (src/math/lanes.h) never cross an ABI boundary:
  # GCC's note on the calling convention of 32-byte vector arguments does not
  # apply, and no pragma silences it.
  target_compile_options(p35p_core PRIVATE -Wno-psabi)
endif()

if(P35P_BUILD_TESTS)
  enable_testing()
  foreach(name test_p35p test_pose_focal_ransac test_sturm bench_native)
    add_executable(${name} tests/${name}.cc)
    target_link_libraries(${name} PRIVATE p35p::core)
    target_compile_options(${name} PRIVATE ${P35P_EXTRA_FLAGS})
  endforeach()
  # test_sturm tests an internal header (src/math/).
  target_include_directories(test_sturm PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    target_compile_options(test_sturm PRIVATE -Wno-psabi)
  endif()
  add_test(NAME test_p35p COMMAND test_p35p)
  add_test(NAME test_sturm COMMAND test_sturm)
  add_test(NAME test_pose_focal_ransac COMMAND test_pose_focal_ransac)
  add_test(NAME bench_native_smoke COMMAND bench_native --quick)
endif()

if(P35P_BUILD_PYTHON)
  find_package(Python 3.9 COMPONENTS Interpreter Development.Module REQUIRED)
  execute_process(
    COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
    OUTPUT_VARIABLE nanobind_ROOT OUTPUT_STRIP_TRAILING_WHITESPACE)
  find_package(nanobind CONFIG REQUIRED)
  nanobind_add_module(_core NB_STATIC bindings/module.cc)
  target_link_libraries(_core PRIVATE p35p::core)
  target_compile_options(_core PRIVATE ${P35P_EXTRA_FLAGS})
  install(TARGETS _core LIBRARY DESTINATION p35p_sfm)
  # Type stubs (_core.pyi, with the docstrings) from the built module, so that
  # editors and type checkers see the native API: stubgen imports the module
  # as the top-level `_core` from the build folder, which needs nothing of the
  # Python package (nor its dependencies, absent under build isolation).
  nanobind_add_stub(
    _core_stub
    MODULE _core
    OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/_core.pyi
    PYTHON_PATH $<TARGET_FILE_DIR:_core>
    DEPENDS _core)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/_core.pyi DESTINATION p35p_sfm)
endif()

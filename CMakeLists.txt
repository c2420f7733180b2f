# Entry point for scikit-build-core: builds only the native core and its
# Python module (the C++ tests are built separately by scripts/test.sh).
cmake_minimum_required(VERSION 3.18)
project(p35p_sfm LANGUAGES CXX)
set(P35P_BUILD_TESTS OFF CACHE BOOL "" FORCE)
set(P35P_BUILD_PYTHON ON CACHE BOOL "" FORCE)
add_subdirectory(native)

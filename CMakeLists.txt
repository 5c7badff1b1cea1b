# The compiled control cycle (planner._cycle), built by `pip install` through scikit-build-core.
#
# It links against the C++ libraries the `pin` and `coal` wheels ship (headers and CMake configs
# under their cmeel prefix; Eigen's and urdfdom-headers' configs from the cmeel-eigen and
# cmeel-urdfdom-headers packages), and compiles DAQP from the C sources of its sdist (MIT), which
# pip fetches from the package index the installing user's pip is configured with
# (-DARMM_DAQP_SOURCE=<folder or .tar.gz>, or the ARMM_DAQP_SOURCE environment variable, for a
# machine without one). No -march=native: Eigen's alignment must match the wheels'.
cmake_minimum_required(VERSION 3.18...3.31)
project(armm_cycle LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)

# ---- pinocchio and coal, from the wheels ---------------------------------------------------------
execute_process(COMMAND "${Python_EXECUTABLE}" -m cmeel cmake
                OUTPUT_VARIABLE CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE RESULT_VARIABLE cmeel_failed)
if(cmeel_failed OR NOT EXISTS "${CMEEL_PREFIX}")
  message(FATAL_ERROR "the pin and coal wheels' prefix was not found (python -m cmeel cmake): install pin and coal")
endif()
list(APPEND CMAKE_PREFIX_PATH "${CMEEL_PREFIX}")
find_package(pinocchio 4.1.0 EXACT REQUIRED)  # the versions pyproject.toml pins, at build and at run time
find_package(coal 3.0.3 EXACT REQUIRED)
message(STATUS "pinocchio ${pinocchio_VERSION} and coal ${coal_VERSION} from ${CMEEL_PREFIX}")

# ---- DAQP, from its sdist -------------------------------------------------------------------------
set(ARMM_DAQP_VERSION 0.11.0)
set(ARMM_DAQP_SOURCE "$ENV{ARMM_DAQP_SOURCE}" CACHE PATH "DAQP's C sources: a folder holding csrc/, or its sdist")
set(daqp_root "${CMAKE_BINARY_DIR}/daqp-${ARMM_DAQP_VERSION}")
if(NOT EXISTS "${daqp_root}/csrc/src/daqp.c")
  set(sdist "${ARMM_DAQP_SOURCE}")
  if(sdist STREQUAL "")
    set(download "${CMAKE_BINARY_DIR}/daqp-download")
    message(STATUS "fetching DAQP ${ARMM_DAQP_VERSION}'s sources (pip download --no-binary daqp)")
    execute_process(COMMAND "${Python_EXECUTABLE}" -m pip download --quiet --no-deps --no-binary daqp
                            "daqp==${ARMM_DAQP_VERSION}" -d "${download}"
                    RESULT_VARIABLE pip_failed)
    file(GLOB sdist "${download}/daqp-${ARMM_DAQP_VERSION}.tar.gz")
    if(pip_failed OR NOT sdist)
      message(FATAL_ERROR "DAQP's sources could not be fetched: pip download daqp==${ARMM_DAQP_VERSION} "
                          "--no-binary daqp failed; give them with ARMM_DAQP_SOURCE=<its sdist or folder>")
    endif()
  endif()
  if(IS_DIRECTORY "${sdist}")
    file(COPY "${sdist}/" DESTINATION "${daqp_root}")
  else()
    file(ARCHIVE_EXTRACT INPUT "${sdist}" DESTINATION "${CMAKE_BINARY_DIR}")
  endif()
endif()
file(GLOB daqp_sources "${daqp_root}/csrc/src/*.c")
add_library(daqp STATIC ${daqp_sources})
target_include_directories(daqp PUBLIC "${daqp_root}/csrc/include")
# the flags of the daqp wheel's own build (its setup.py), without its timing (-DPROFILING)
target_compile_options(daqp PRIVATE -O3 -fassociative-math -fno-signed-zeros -fno-trapping-math)

# ---- the step -------------------------------------------------------------------------------------
add_library(armm_cycle STATIC cpp/cycle/kinematics.cpp cpp/cycle/geometry.cpp cpp/cycle/limits.cpp
                              cpp/cycle/qp.cpp cpp/cycle/step.cpp)
target_link_libraries(armm_cycle PUBLIC pinocchio::pinocchio_default coal::coal daqp)
# sums as written (the reference's order): no fused multiply-adds where the target has them
target_compile_options(armm_cycle PRIVATE -O2 -ffp-contract=off -Wall)

execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
                OUTPUT_VARIABLE nanobind_ROOT OUTPUT_STRIP_TRAILING_WHITESPACE)
find_package(nanobind CONFIG REQUIRED)
# (NOSTRIP: its symbols stay, for a backtrace or a profile of the control loop)
nanobind_add_module(_cycle NB_STATIC NOMINSIZE NOSTRIP cpp/cycle/bindings.cpp)
target_link_libraries(_cycle PRIVATE armm_cycle)
set_target_properties(_cycle PROPERTIES INSTALL_RPATH "$ORIGIN/../cmeel.prefix/lib" BUILD_WITH_INSTALL_RPATH ON)
install(TARGETS _cycle LIBRARY DESTINATION planner)

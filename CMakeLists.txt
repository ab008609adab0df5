cmake_minimum_required(VERSION 3.15...3.31)
project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

set(PYBIND11_FINDPYTHON ON)
find_package(pybind11 CONFIG REQUIRED)

file(GLOB AOPE_CORE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/aope_sim_node/src/*.cpp)
python_add_library(_core MODULE ${AOPE_CORE_SOURCES} WITH_SOABI)
target_link_libraries(_core PRIVATE pybind11::headers)
target_compile_definitions(_core PRIVATE AOPE_VERSION_INFO=${PROJECT_VERSION})
target_compile_options(_core PRIVATE -O2 -Wall -Wextra)
# the record builder's copy-and-check loops and the stamper's prefix comparison vectorise at -O3
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/aope_sim_node/src/records.cpp
                            ${CMAKE_CURRENT_SOURCE_DIR}/aope_sim_node/src/stamper.cpp PROPERTIES COMPILE_OPTIONS -O3)
# the actor's rows must not depend on each other or on the SIMD width: no fused multiply-add (mlp.hpp); its 8-float
# vectors live in always-inlined helpers, so the ABI note on passing them does not apply
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/aope_sim_node/src/mlp.cpp
                            PROPERTIES COMPILE_OPTIONS "-O3;-ffp-contract=off;-Wno-psabi")

install(TARGETS _core DESTINATION aope_sim_node/sim)

# The compiled PPO update (aope_trainer/ppo/update.py): one AVX2+FMA build of the chain, picked at run time where the
# CPU has them, and a portable one; -O3 vectorises the elementwise loops (tanh', Adam) for each, Adam's square root
# only without errno (-fno-math-errno: the same IEEE results; with errno Adam alone took ~45 % of a chain's time)
set(AOPE_PPO_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/aope_trainer/ppo/src)
python_add_library(_ppo MODULE ${AOPE_PPO_SOURCES}/bindings.cpp ${AOPE_PPO_SOURCES}/chain_avx2.cpp
                   ${AOPE_PPO_SOURCES}/chain_portable.cpp WITH_SOABI)
target_link_libraries(_ppo PRIVATE pybind11::headers)
target_compile_options(_ppo PRIVATE -O3 -fno-math-errno -Wall -Wextra)
set_source_files_properties(${AOPE_PPO_SOURCES}/chain_avx2.cpp PROPERTIES COMPILE_OPTIONS "-mavx2;-mfma;-Wno-psabi")
install(TARGETS _ppo DESTINATION aope_trainer/ppo)

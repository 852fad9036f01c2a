# CMake toolchain for cross-building llama.cpp (llama-cpp-sys-2) for the
# Raspberry Pi 5 on an x86-64 Debian machine (scripts/build-pi.sh, `make pi`).
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)
set(CMAKE_C_COMPILER aarch64-linux-gnu-gcc)
set(CMAKE_CXX_COMPILER aarch64-linux-gnu-g++)
set(CMAKE_FIND_ROOT_PATH /usr/aarch64-linux-gnu)
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)
# The Pi 5's Cortex-A76 is Armv8.2-A with the dot-product and fp16 extensions,
# which ggml's quantised (Q4) kernels use. llama-cpp-sys-2 pins plain armv8-a
# for every aarch64 Linux build that is not `target-cpu=native` (its build.rs),
# and -march=cortex-a76 is not a GCC architecture name, so the architecture is
# set here, over the crate's -D (a FORCEd cache entry wins).
set(GGML_CPU_ARM_ARCH "armv8.2-a+dotprod+fp16" CACHE STRING "Pi 5 (Cortex-A76)" FORCE)

# The C++17 client of `needlefuse stream` (docs/stream.md, "A C++ client").
#   cmake -S examples/cpp -B build/cpp -DCMAKE_BUILD_TYPE=Release && cmake --build build/cpp
cmake_minimum_required(VERSION 3.13)
project(needlefuse_client CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Threads REQUIRED)
add_executable(needlefuse_client needlefuse_client.cpp)
target_link_libraries(needlefuse_client PRIVATE Threads::Threads)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(needlefuse_client PRIVATE -Wall -Wextra -Wpedantic)
endif()

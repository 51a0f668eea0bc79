# The libFuzzer targets of jfd3_ros (issue 8; fuzz/README.md). A standalone CMake project, not
# part of the catkin build: the catkin build uses g++, libFuzzer needs clang. The targets compile
# the project's sources directly, with coverage instrumentation, AddressSanitizer and
# UndefinedBehaviorSanitizer. scripts/fuzz.sh configures, builds and runs it:
#
#   cmake -S fuzz -B build/fuzz -G Ninja -DCMAKE_CXX_COMPILER=clang++ && cmake --build build/fuzz -j2
#
# One fuzz_<target>.cpp per target; seeds in corpus/<target>/, an optional <target>.dict.
cmake_minimum_required(VERSION 3.13)
project(jfd3_fuzz CXX)

if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
  message(FATAL_ERROR "fuzz/ needs clang (libFuzzer): configure with -DCMAKE_CXX_COMPILER=clang++")
endif()
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Fuzz)
endif()
# The build type's own flags are replaced by these (no -DNDEBUG: asserts stay on).
set(CMAKE_CXX_FLAGS_FUZZ "")

get_filename_component(JFD3_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/.. ABSOLUTE)
find_package(Eigen3 REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)
find_package(nlohmann_json 3 REQUIRED)

# The engine's vector level, as CMakeLists.txt sets it (the code paths under test are those).
if(CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64")
  set(JFD3_FUZZ_MARCH "x86-64-v3" CACHE STRING "-march= value for the fuzzed sources")
else()
  set(JFD3_FUZZ_MARCH "native" CACHE STRING "-march= value for the fuzzed sources")
endif()

set(JFD3_SANITIZERS -fsanitize=address,undefined -fno-sanitize-recover=undefined)
add_compile_options(-O1 -gline-tables-only -fno-omit-frame-pointer ${JFD3_SANITIZERS}
                    -march=${JFD3_FUZZ_MARCH})
add_compile_definitions(EIGEN_STACK_ALLOCATION_LIMIT=524288)
include_directories(${JFD3_ROOT}/include ${CMAKE_CURRENT_SOURCE_DIR})
include_directories(SYSTEM ${EIGEN3_INCLUDE_DIRS} ${OpenCV_INCLUDE_DIRS})

# The sources under test, instrumented for coverage (fuzzer-no-link) and linked as static
# archives, so each target pulls in only the objects it uses.
file(GLOB_RECURSE JFD3_CORE_SOURCES CONFIGURE_DEPENDS ${JFD3_ROOT}/src/core/*.cpp)
list(FILTER JFD3_CORE_SOURCES EXCLUDE REGEX "/src/core/data/")
add_library(fuzz_jfd3_core STATIC ${JFD3_CORE_SOURCES})
target_link_libraries(fuzz_jfd3_core PUBLIC nlohmann_json::nlohmann_json ${OpenCV_LIBS} pthread)

add_library(fuzz_jfd3_data STATIC
  ${JFD3_ROOT}/src/core/data/blur.cpp
  ${JFD3_ROOT}/src/core/data/blur_dataset.cpp
  ${JFD3_ROOT}/src/core/data/coco.cpp
  ${JFD3_ROOT}/src/core/data/coco_eval.cpp
  ${JFD3_ROOT}/src/core/data/json_io.cpp
  ${JFD3_ROOT}/src/core/data/scr.cpp)
target_link_libraries(fuzz_jfd3_data PUBLIC nlohmann_json::nlohmann_json opencv_core
                      opencv_imgproc opencv_imgcodecs opencv_videoio)

# The ROS-free frame conversion of the nodelet; only the sensor_msgs/Image type (headers).
add_library(fuzz_jfd3_ros STATIC ${JFD3_ROOT}/src/ros/frame_conversion.cpp)
target_link_libraries(fuzz_jfd3_ros PUBLIC opencv_core opencv_imgproc)

foreach(lib fuzz_jfd3_core fuzz_jfd3_data fuzz_jfd3_ros)
  target_compile_options(${lib} PRIVATE -fsanitize=fuzzer-no-link)
endforeach()

function(jfd3_fuzz_target name)
  add_executable(fuzz_${name} fuzz_${name}.cpp)
  target_compile_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_${name} PRIVATE -fsanitize=fuzzer ${JFD3_SANITIZERS})
  target_link_libraries(fuzz_${name} PRIVATE ${ARGN})
endfunction()

jfd3_fuzz_target(safetensors fuzz_jfd3_core)
jfd3_fuzz_target(model_load fuzz_jfd3_core)
jfd3_fuzz_target(coco_gt fuzz_jfd3_data)
jfd3_fuzz_target(coco_results fuzz_jfd3_data)
jfd3_fuzz_target(blur_labels fuzz_jfd3_data)
jfd3_fuzz_target(preprocess fuzz_jfd3_core)
jfd3_fuzz_target(frame_conversion fuzz_jfd3_ros fuzz_jfd3_core)

cmake_minimum_required(VERSION 3.0.2)
project(jfd3_ros)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
option(JFD3_WERROR "Treat compiler warnings as errors (CI turns this on)" OFF)
# Vector extensions for the engine: on x86-64 the v3 level (AVX2 + FMA, every x86 CPU since
# 2015), which Eigen then uses instead of SSE2. Not AVX-512: on this project's Zen 4 machines it
# brings no FMA throughput over AVX2 (perf_notes.md), and GCC 12's AVX-512 headers trip
# -Wmaybe-uninitialized (a compiler bug). Elsewhere (aarch64 gimbal computers) the host's own.
# Set JFD3_MARCH="" for the compiler default, or any -march value.
if(CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64")
  set(JFD3_MARCH_DEFAULT "x86-64-v3")
else()
  set(JFD3_MARCH_DEFAULT "native")
endif()
set(JFD3_MARCH "${JFD3_MARCH_DEFAULT}" CACHE STRING "-march= value for the engine")
if(JFD3_MARCH)
  add_compile_options(-march=${JFD3_MARCH})
endif()
set(JFD3_WARNINGS -Wall -Wextra)
if(JFD3_WERROR)
  list(APPEND JFD3_WARNINGS -Werror)
endif()

find_package(catkin REQUIRED COMPONENTS
  roscpp
  std_msgs
  geometry_msgs
  sensor_msgs
  visualization_msgs
  diagnostic_msgs
  message_generation
  nodelet
  pluginlib
  image_transport
  cv_bridge
  image_geometry
  diagnostic_updater
  dynamic_reconfigure
  tf2
  tf2_ros
  tf2_geometry_msgs
  rosbag
)
find_package(Eigen3 REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)
find_package(nlohmann_json 3 REQUIRED)

add_message_files(FILES Detection.msg DetectionArray.msg)
generate_messages(DEPENDENCIES std_msgs geometry_msgs)
# >>> ros interface (issue 4): dynamic_reconfigure options (must precede catkin_package)
generate_dynamic_reconfigure_options(cfg/Detector.cfg)
# <<< ros interface (issue 4)

catkin_package(
  INCLUDE_DIRS include
  LIBRARIES jfd3_core
  CATKIN_DEPENDS message_runtime roscpp std_msgs geometry_msgs sensor_msgs visualization_msgs
                 diagnostic_msgs nodelet image_transport cv_bridge image_geometry
                 diagnostic_updater dynamic_reconfigure tf2_ros tf2_geometry_msgs
  DEPENDS EIGEN3 OpenCV
)

# ---------------------------------------------------------------------------------------------
# jfd3_core: the ROS-free engine (include/jfd3/, src/core/). No ROS header may be included here.
# ---------------------------------------------------------------------------------------------
# Every .cpp under src/core/ except src/core/data/ (the data/eval library below).
file(GLOB_RECURSE JFD3_CORE_SOURCES CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/src/core/*.cpp)
list(FILTER JFD3_CORE_SOURCES EXCLUDE REGEX "/src/core/data/")
add_library(jfd3_core ${JFD3_CORE_SOURCES})
target_include_directories(jfd3_core PUBLIC include)
# Third-party headers are SYSTEM: their warnings (Eigen's AVX code has some) are not ours.
target_include_directories(jfd3_core SYSTEM PUBLIC ${EIGEN3_INCLUDE_DIRS} ${OpenCV_INCLUDE_DIRS})
# Only the OpenCV modules the engine calls (cv::Mat, cvtColor, resize): imgcodecs and videoio map
# ~50 MB of shared libraries into every process that links them, the detector's included. Tools
# and tests that read files link those modules themselves.
target_link_libraries(jfd3_core PUBLIC opencv_core opencv_imgproc
                      PRIVATE nlohmann_json::nlohmann_json)
# Eigen's GEMM takes its packing buffers from the stack up to this many bytes, from the heap
# above. The kernels tile their products to stay under it (no heap allocation in the frame loop);
# 512 KiB instead of Eigen's 128 KiB keeps the tiles large enough to be efficient, and is far
# below the 8 MiB stacks of Linux threads. PUBLIC: every unit that instantiates Eigen's templates
# must agree on it.
target_compile_definitions(jfd3_core PUBLIC EIGEN_STACK_ALLOCATION_LIMIT=524288)
target_compile_options(jfd3_core PRIVATE ${JFD3_WARNINGS})

# >>> data/eval (issue 5)
# jfd3_data: what jfd3_blur and jfd3_eval share (COCO JSON, motion blur, PSNR and blur levels,
# the COCO evaluator, SCR, the PR plot). ROS-free, like jfd3_core. The frame sources and the
# dataset writer (video decoding) are a library of their own: OpenCV's videoio loads ~240 shared
# libraries, half a second at every start of a tool that does not need it.
add_library(jfd3_data
  src/core/data/blur.cpp
  src/core/data/cli.cpp
  src/core/data/coco.cpp
  src/core/data/coco_eval.cpp
  src/core/data/eval_report.cpp
  src/core/data/json_io.cpp
  src/core/data/pr_plot.cpp
  src/core/data/scr.cpp
)
target_include_directories(jfd3_data PUBLIC include ${OpenCV_INCLUDE_DIRS})
target_link_libraries(jfd3_data PUBLIC opencv_core opencv_imgproc opencv_imgcodecs
                      nlohmann_json::nlohmann_json)
target_compile_options(jfd3_data PRIVATE ${JFD3_WARNINGS})
add_library(jfd3_blur_dataset src/core/data/blur_dataset.cpp)
target_link_libraries(jfd3_blur_dataset PUBLIC jfd3_data opencv_videoio)
target_compile_options(jfd3_blur_dataset PRIVATE ${JFD3_WARNINGS})
add_executable(jfd3_blur src/tools/jfd3_blur.cpp)
target_link_libraries(jfd3_blur jfd3_blur_dataset)
add_executable(jfd3_eval src/tools/jfd3_eval.cpp)
target_link_libraries(jfd3_eval jfd3_data)
foreach(tool jfd3_blur jfd3_eval)
  target_compile_options(${tool} PRIVATE ${JFD3_WARNINGS})
endforeach()
install(TARGETS jfd3_data jfd3_blur_dataset jfd3_blur jfd3_eval
  ARCHIVE DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  LIBRARY DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  RUNTIME DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
# <<< data/eval (issue 5)

# ---------------------------------------------------------------------------------------------
# Command-line tools (src/tools/, one file each)
# ---------------------------------------------------------------------------------------------
# jfd3_detect (images, folders, videos, COCO ground truth -> COCO results) and jfd3_bench (the
# engine against PyTorch and ONNX Runtime). The default model is the shipped one.
set(JFD3_DEFAULT_MODEL ${PROJECT_SOURCE_DIR}/models/jfd3_n.safetensors)
foreach(tool jfd3_detect jfd3_bench)
  add_executable(${tool} src/tools/${tool}.cpp)
  target_link_libraries(${tool} jfd3_core jfd3_data)
  target_compile_definitions(${tool} PRIVATE JFD3_DEFAULT_MODEL="${JFD3_DEFAULT_MODEL}"
                                             JFD3_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  target_compile_options(${tool} PRIVATE ${JFD3_WARNINGS})
endforeach()
target_link_libraries(jfd3_detect opencv_videoio)  # --video
install(TARGETS jfd3_core jfd3_detect jfd3_bench
  ARCHIVE DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  LIBRARY DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  RUNTIME DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})


# >>> ros interface (issue 4)
# ROS interface (src/ros/, docs/ros.md). jfd3_ros_support holds what is testable without a ROS
# master (bearings, frame conversion and checks, parameter ranges, timing windows); the nodelet
# is one .cpp over it; `detector` (rosrun jfd3_ros detector) loads the same nodelet with
# nodelet::Loader. nodelet_plugins.xml names lib/libjfd3_ros_nodelet.
add_library(jfd3_ros_support STATIC
  src/ros/bearing.cpp
  src/ros/frame_conversion.cpp
  src/ros/latency_stats.cpp
  src/ros/parameters.cpp
)
set_target_properties(jfd3_ros_support PROPERTIES POSITION_INDEPENDENT_CODE ON)
target_include_directories(jfd3_ros_support PUBLIC include PRIVATE ${catkin_INCLUDE_DIRS})
target_link_libraries(jfd3_ros_support PUBLIC jfd3_core ${catkin_LIBRARIES})
target_compile_options(jfd3_ros_support PRIVATE ${JFD3_WARNINGS})

add_library(jfd3_ros_nodelet src/ros/detector_nodelet.cpp)
target_link_libraries(jfd3_ros_nodelet jfd3_ros_support jfd3_core ${catkin_LIBRARIES})
target_include_directories(jfd3_ros_nodelet PRIVATE ${catkin_INCLUDE_DIRS})
add_dependencies(jfd3_ros_nodelet ${PROJECT_NAME}_gencfg ${${PROJECT_NAME}_EXPORTED_TARGETS}
                 ${catkin_EXPORTED_TARGETS})
target_compile_options(jfd3_ros_nodelet PRIVATE ${JFD3_WARNINGS})
# ~model's default when unset (rosrun jfd3_ros detector): the shipped model, as for the tools.
target_compile_definitions(jfd3_ros_nodelet PRIVATE JFD3_DEFAULT_MODEL="${JFD3_DEFAULT_MODEL}")

add_executable(jfd3_ros_detector_node src/ros/detector_node.cpp)
set_target_properties(jfd3_ros_detector_node PROPERTIES OUTPUT_NAME detector)
target_link_libraries(jfd3_ros_detector_node ${catkin_LIBRARIES})
target_include_directories(jfd3_ros_detector_node PRIVATE ${catkin_INCLUDE_DIRS})
target_compile_options(jfd3_ros_detector_node PRIVATE ${JFD3_WARNINGS})
# Loading the plugin needs the library built, though nothing links it.
add_dependencies(jfd3_ros_detector_node jfd3_ros_nodelet)

# detection_monitor: per-frame lines and a summary (demo.launch, latency measurements).
add_executable(jfd3_ros_detection_monitor src/ros/detection_monitor.cpp)
set_target_properties(jfd3_ros_detection_monitor PROPERTIES OUTPUT_NAME detection_monitor)
target_link_libraries(jfd3_ros_detection_monitor jfd3_ros_support ${catkin_LIBRARIES})
target_include_directories(jfd3_ros_detection_monitor PRIVATE ${catkin_INCLUDE_DIRS})
target_compile_definitions(jfd3_ros_detection_monitor PRIVATE
  JFD3_REFERENCE_MODEL="${CMAKE_CURRENT_BINARY_DIR}/golden/reference_model.safetensors")
add_dependencies(jfd3_ros_detection_monitor ${${PROJECT_NAME}_EXPORTED_TARGETS})
target_compile_options(jfd3_ros_detection_monitor PRIVATE ${JFD3_WARNINGS})

# jfd3_make_bag: a video or image sequence -> Image + CameraInfo (+ static TF) bag.
add_executable(jfd3_make_bag src/tools/jfd3_make_bag.cpp)
target_include_directories(jfd3_make_bag PRIVATE ${catkin_INCLUDE_DIRS} ${OpenCV_INCLUDE_DIRS})
target_link_libraries(jfd3_make_bag jfd3_ros_support ${catkin_LIBRARIES} ${OpenCV_LIBS})
target_compile_options(jfd3_make_bag PRIVATE ${JFD3_WARNINGS})

# The demo bag (demo.launch): every 5th frame of the bundled CC0 clip at 6 Hz, with camera_info
# and a static gimbal transform, written into the devel space's share folder, where
# $(find jfd3_ros)/demo/... finds it. Nothing large is committed.
set(JFD3_DEMO_DIR ${CATKIN_DEVEL_PREFIX}/${CATKIN_PACKAGE_SHARE_DESTINATION}/demo)
set(JFD3_DEMO_CLIP ${PROJECT_SOURCE_DIR}/test/fixtures/IR_DRONE_025.mp4)
add_custom_command(
  OUTPUT ${JFD3_DEMO_DIR}/ir_drone_025.bag
  COMMAND ${CMAKE_COMMAND} -E make_directory ${JFD3_DEMO_DIR}
  COMMAND jfd3_make_bag --video ${JFD3_DEMO_CLIP} --every 5 --rate 6 --out
          ${JFD3_DEMO_DIR}/ir_drone_025.bag --static-tf base_link 0 0 1.5 0 -5 0
  DEPENDS jfd3_make_bag ${JFD3_DEMO_CLIP}
  COMMENT "Writing the demo bag from the bundled IR clip"
  VERBATIM)
add_custom_target(jfd3_demo_bag ALL DEPENDS ${JFD3_DEMO_DIR}/ir_drone_025.bag)

install(TARGETS jfd3_ros_nodelet jfd3_ros_detector_node jfd3_ros_detection_monitor jfd3_make_bag
  ARCHIVE DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  LIBRARY DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  RUNTIME DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
install(FILES nodelet_plugins.xml DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
install(FILES ${JFD3_DEMO_DIR}/ir_drone_025.bag DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION}/demo)
install(DIRECTORY launch config rviz cfg models DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION}
        USE_SOURCE_PERMISSIONS)
install(DIRECTORY include/jfd3_ros/ DESTINATION ${CATKIN_PACKAGE_INCLUDE_DESTINATION})
# <<< ros interface (issue 4)

# ---------------------------------------------------------------------------------------------
# Tests. Engine gtests run without a ROS master; ROS tests are rostests with a real roscore.
# ---------------------------------------------------------------------------------------------
if(CATKIN_ENABLE_TESTING)
  find_package(rostest REQUIRED)

  # Golden tensors and reference weights: made by the PyTorch reference (training/) from a fixed
  # seed at build time, so the repository carries no large fixtures.
  set(JFD3_GOLDEN_DIR ${CMAKE_CURRENT_BINARY_DIR}/golden)
  file(GLOB_RECURSE JFD3_TRAINING_SOURCES CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/training/jfd3/*.py)
  add_custom_command(
    OUTPUT ${JFD3_GOLDEN_DIR}/stamp
    COMMAND ${CMAKE_COMMAND} -E env PYTHONPATH=${PROJECT_SOURCE_DIR}/training
            /usr/bin/python3 -m jfd3.golden --out ${JFD3_GOLDEN_DIR}
    COMMAND ${CMAKE_COMMAND} -E touch ${JFD3_GOLDEN_DIR}/stamp
    DEPENDS ${JFD3_TRAINING_SOURCES}
    COMMENT "Generating golden tensors with the PyTorch reference model"
    VERBATIM)
  add_custom_target(jfd3_golden DEPENDS ${JFD3_GOLDEN_DIR}/stamp)

  # Engine tests: one test/engine/test_<name>.cpp each, registered by file name. They read the
  # golden tensors through test/engine/parity.h.
  file(GLOB JFD3_ENGINE_TESTS CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/test/engine/test_*.cpp)
  foreach(test_source ${JFD3_ENGINE_TESTS})
    get_filename_component(test_name ${test_source} NAME_WE)
    catkin_add_gtest(${test_name} ${test_source})
    # imgcodecs and videoio: the tests that read the fixture frames and the bundled clip;
    # jfd3_data: the evaluator's box_iou, an IoU independent of the engine's own (NMS).
    target_link_libraries(${test_name} jfd3_core jfd3_data opencv_imgcodecs opencv_videoio
                          gtest_main)
    target_compile_definitions(${test_name} PRIVATE JFD3_GOLDEN_DIR="${JFD3_GOLDEN_DIR}"
                                                   JFD3_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                                   JFD3_DETECT_BIN="$<TARGET_FILE:jfd3_detect>")
    target_compile_options(${test_name} PRIVATE ${JFD3_WARNINGS})
    add_dependencies(${test_name} jfd3_golden jfd3_detect)
  endforeach()

  # >>> data/eval (issue 5)
  # Data/eval gtests. The real-frame tests read ../shared/data beside the repository (the real
  # path: the workspace's package folder is made of links); JFD3_DATA_DIR overrides it at run time.
  get_filename_component(JFD3_REPO_ROOT ${PROJECT_SOURCE_DIR}/CMakeLists.txt REALPATH)
  get_filename_component(JFD3_REPO_ROOT ${JFD3_REPO_ROOT} DIRECTORY)
  foreach(test_name test_coco_eval test_blur test_scr test_data_tools)
    catkin_add_gtest(${test_name} test/${test_name}.cpp)
    target_link_libraries(${test_name} jfd3_blur_dataset gtest_main)
    target_compile_definitions(${test_name} PRIVATE
      JFD3_SHARED_DATA="${JFD3_REPO_ROOT}/../shared/data"
      JFD3_EVAL_FIXTURES="${JFD3_REPO_ROOT}/test/fixtures/eval"
      JFD3_BLUR_BIN="$<TARGET_FILE:jfd3_blur>"
      JFD3_EVAL_BIN="$<TARGET_FILE:jfd3_eval>")
    target_compile_options(${test_name} PRIVATE ${JFD3_WARNINGS})
  endforeach()
  add_dependencies(test_data_tools jfd3_blur jfd3_eval)
  # <<< data/eval (issue 5)

  # >>> ros interface (issue 4)
  # Plain gtests of the ROS interface's helpers (no master).
  foreach(test_name test_ros_bearing test_ros_frame_conversion test_ros_latency_stats
                    test_ros_parameters)
    catkin_add_gtest(${test_name} test/ros/${test_name}.cpp)
    target_link_libraries(${test_name} jfd3_ros_support gtest_main)
    target_include_directories(${test_name} PRIVATE ${catkin_INCLUDE_DIRS})
    target_compile_options(${test_name} PRIVATE ${JFD3_WARNINGS})
  endforeach()

  # rostests: a real roscore and nodelet manager. One gtest binary; each .test file runs the
  # suites that fit its graph. Their data sit in the devel space's share/jfd3_ros/test_data, where
  # the .test files find them with $(find jfd3_ros)/test_data/... (args, so they can be
  # overridden): a link to the fixed-seed reference weights, and a bag written from the bundled
  # clip for bag.launch (12 mono16 frames at 4 Hz, camera_info, /tf_static).
  set(JFD3_ROS_TEST_DATA ${CATKIN_DEVEL_PREFIX}/${CATKIN_PACKAGE_SHARE_DESTINATION}/test_data)
  # (A stamp beside the link: make would judge the link by its target's older time.)
  add_custom_command(
    OUTPUT ${JFD3_ROS_TEST_DATA}/reference_model.stamp
    COMMAND ${CMAKE_COMMAND} -E make_directory ${JFD3_ROS_TEST_DATA}
    COMMAND ${CMAKE_COMMAND} -E create_symlink ${JFD3_GOLDEN_DIR}/reference_model.safetensors
            ${JFD3_ROS_TEST_DATA}/reference_model.safetensors
    COMMAND ${CMAKE_COMMAND} -E touch ${JFD3_ROS_TEST_DATA}/reference_model.stamp
    DEPENDS ${JFD3_GOLDEN_DIR}/stamp
    VERBATIM)
  add_custom_command(
    OUTPUT ${JFD3_ROS_TEST_DATA}/drone_320x256.bag
    COMMAND ${CMAKE_COMMAND} -E make_directory ${JFD3_ROS_TEST_DATA}
    COMMAND jfd3_make_bag --video ${JFD3_DEMO_CLIP} --every 10 --max-frames 12 --rate 4
            --encoding mono16 --out ${JFD3_ROS_TEST_DATA}/drone_320x256.bag
            --static-tf base_link 0 0 1 30 -10 0
    DEPENDS jfd3_make_bag ${JFD3_DEMO_CLIP}
    VERBATIM)
  add_custom_target(jfd3_ros_test_data DEPENDS ${JFD3_ROS_TEST_DATA}/reference_model.stamp
                                               ${JFD3_ROS_TEST_DATA}/drone_320x256.bag)
  add_dependencies(jfd3_ros_test_data jfd3_golden)

  add_executable(test_ros_detector EXCLUDE_FROM_ALL test/ros/test_ros_detector.cpp)
  target_link_libraries(test_ros_detector jfd3_ros_support ${catkin_LIBRARIES} ${GTEST_LIBRARIES})
  target_include_directories(test_ros_detector PRIVATE ${catkin_INCLUDE_DIRS} ${GTEST_INCLUDE_DIRS})
  target_compile_options(test_ros_detector PRIVATE ${JFD3_WARNINGS})
  add_dependencies(test_ros_detector ${${PROJECT_NAME}_EXPORTED_TARGETS} jfd3_ros_test_data
                   jfd3_ros_nodelet jfd3_ros_detector_node)
  if(TARGET tests)
    add_dependencies(tests test_ros_detector)
  endif()
  add_rostest(test/ros/detector_nodelet.test DEPENDENCIES test_ros_detector)
  add_rostest(test/ros/detector_node.test DEPENDENCIES test_ros_detector)
  add_rostest(test/ros/bag.test DEPENDENCIES test_ros_detector)
  # <<< ros interface (issue 4)

  # >>> reliability (issue 8)
  # Soak, several cameras in one manager, faults, sim time going backwards (docs/reliability.md):
  # one gtest binary, a .test file per graph. The SIGINT/SIGTERM test starts `detector` itself.
  add_executable(test_ros_reliability EXCLUDE_FROM_ALL test/ros/test_ros_reliability.cpp)
  target_link_libraries(test_ros_reliability jfd3_ros_support ${catkin_LIBRARIES} ${GTEST_LIBRARIES})
  target_include_directories(test_ros_reliability PRIVATE ${catkin_INCLUDE_DIRS}
                                                          ${GTEST_INCLUDE_DIRS})
  target_compile_options(test_ros_reliability PRIVATE ${JFD3_WARNINGS})
  add_dependencies(test_ros_reliability ${${PROJECT_NAME}_EXPORTED_TARGETS} jfd3_ros_test_data
                   jfd3_ros_nodelet jfd3_ros_detector_node)
  if(TARGET tests)
    add_dependencies(tests test_ros_reliability)
  endif()
  foreach(test_file soak multi faults simtime)
    add_rostest(test/ros/${test_file}.test DEPENDENCIES test_ros_reliability)
  endforeach()
  # <<< reliability (issue 8)

  add_rostest_gtest(test_messages_roundtrip test/messages_roundtrip.test
                    test/test_messages_roundtrip.cpp)
  target_link_libraries(test_messages_roundtrip ${catkin_LIBRARIES})
  target_include_directories(test_messages_roundtrip PRIVATE ${catkin_INCLUDE_DIRS})
  target_compile_options(test_messages_roundtrip PRIVATE ${JFD3_WARNINGS})
  add_dependencies(test_messages_roundtrip ${${PROJECT_NAME}_EXPORTED_TARGETS})
endif()

install(DIRECTORY include/jfd3/ DESTINATION ${CATKIN_GLOBAL_INCLUDE_DESTINATION}/jfd3)

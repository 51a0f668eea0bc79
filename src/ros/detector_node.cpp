// `rosrun jfd3_ros detector`: the jfd3_ros/Detector nodelet in a process of its own, loaded with
// nodelet::Loader (image_proc's pattern), so the node and the nodelet are the same code.
//
//   rosrun jfd3_ros detector image:=/camera/image_raw _model:=/path/to/jfd3_n.safetensors
#include <csignal>

#include <nodelet/loader.h>
#include <ros/ros.h>

namespace {

// SIGTERM (systemd, docker stop, roslaunch's second try) shuts down as SIGINT does: spin()
// returns and the loader unloads the nodelet, which finishes its frame and joins its worker.
// Without this the default action kills the process mid-frame. requestShutdown() only sets a
// flag, which is what a signal handler may do.
void on_sigterm(int) { ros::requestShutdown(); }

}  // namespace

int main(int argc, char** argv) {
  ros::init(argc, argv, "detector");
  std::signal(SIGTERM, on_sigterm);
  ros::NodeHandle pnh("~");

  // The two mistakes people make first, with what to type instead.
  if (ros::names::remap("image") == "image" && ros::this_node::getNamespace() == "/") {
    ROS_WARN(
        "Topic 'image' has not been remapped and the node runs in the root namespace, so it "
        "listens on /image. Typical command-line usage:\n"
        "\t$ rosrun jfd3_ros detector image:=/camera/image_raw _model:=/path/to/model.safetensors\n"
        "or, to run it in the camera's namespace:\n"
        "\t$ ROS_NAMESPACE=camera rosrun jfd3_ros detector image:=image_raw _model:=...");
  }
  if (!pnh.hasParam("model")) {
    ROS_ERROR(
        "No model given (~model is not set). Typical command-line usage:\n"
        "\t$ rosrun jfd3_ros detector image:=/camera/image_raw _model:=/path/to/model.safetensors\n"
        "or, with the shipped parameters: roslaunch jfd3_ros detector.launch model:=...");
  }

  nodelet::Loader manager(false);  // no load/unload services: this process hosts one nodelet
  const nodelet::M_string remappings(ros::names::getRemappings());
  const nodelet::V_string nargv(argv + 1, argv + argc);
  if (!manager.load(ros::this_node::getName(), "jfd3_ros/Detector", remappings, nargv)) {
    ROS_FATAL(
        "could not load the nodelet jfd3_ros/Detector. Is the workspace sourced (source "
        "devel/setup.bash) and the package built? `rospack plugins --attrib=plugin nodelet` "
        "should list jfd3_ros.");
    return 1;
  }
  ros::spin();
  return 0;
}

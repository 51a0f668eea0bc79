// What the reliability rostests (test_ros_reliability.cpp) measure besides messages: the
// process behind a ROS node (its pid, from the node's own XML-RPC server), its resident memory
// (/proc/<pid>/status), percentiles and a least-squares slope.
#pragma once
#include <signal.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <string>
#include <utility>
#include <vector>

#include <ros/master.h>
#include <ros/network.h>
#include <ros/ros.h>
#include <xmlrpcpp/XmlRpc.h>

namespace jfd3_ros_test {

// The pid of a running node, asked of the node itself (getPid, ROS master API); -1 if unknown.
inline int node_pid(const std::string& node) {
  XmlRpc::XmlRpcValue args, result, payload;
  args[0] = ros::this_node::getName();
  args[1] = node;
  if (!ros::master::execute("lookupNode", args, result, payload, false)) return -1;
  std::string host;
  uint32_t port = 0;
  if (!ros::network::splitURI(static_cast<std::string>(payload), host, port)) return -1;
  XmlRpc::XmlRpcClient client(host.c_str(), static_cast<int>(port), "/");
  XmlRpc::XmlRpcValue pid_args, pid_result;
  pid_args[0] = ros::this_node::getName();
  if (!client.execute("getPid", pid_args, pid_result) || client.isFault()) return -1;
  if (pid_result.getType() != XmlRpc::XmlRpcValue::TypeArray || pid_result.size() < 3) return -1;
  return static_cast<int>(pid_result[2]);
}

inline bool process_alive(int pid) { return pid > 0 && ::kill(pid, 0) == 0; }

// VmRSS of a process in kB; -1 if it is gone.
inline long rss_kb(int pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind("VmRSS:", 0) == 0) return std::atol(line.c_str() + 6);
  return -1;
}

// Nearest-rank percentile (p in [0, 100]) of unsorted values; NaN when empty.
inline double percentile(std::vector<double> v, double p) {
  if (v.empty()) return std::nan("");
  std::sort(v.begin(), v.end());
  const size_t rank = static_cast<size_t>(std::ceil(p / 100.0 * static_cast<double>(v.size())));
  return v[std::min(v.size() - 1, rank == 0 ? 0 : rank - 1)];
}

// Least-squares slope dy/dx of (x, y) points; 0 with fewer than two distinct x.
inline double slope(const std::vector<std::pair<double, double>>& xy) {
  if (xy.size() < 2) return 0.0;
  double mx = 0, my = 0;
  for (const auto& p : xy) mx += p.first, my += p.second;
  mx /= static_cast<double>(xy.size());
  my /= static_cast<double>(xy.size());
  double sxx = 0, sxy = 0;
  for (const auto& p : xy) {
    sxx += (p.first - mx) * (p.first - mx);
    sxy += (p.first - mx) * (p.second - my);
  }
  return sxx > 0 ? sxy / sxx : 0.0;
}

}  // namespace jfd3_ros_test

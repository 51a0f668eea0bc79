// Rolling timing windows (include/jfd3_ros/latency_stats.h): nearest-rank quantiles, window
// eviction and resizing, without a ROS master.
#include <gtest/gtest.h>

#include "jfd3_ros/latency_stats.h"

namespace {

using jfd3_ros::RollingWindow;

TEST(LatencyStats, EmptyWindowIsZero) {
  RollingWindow w(10);
  EXPECT_EQ(w.summary().count, 0u);
  EXPECT_EQ(w.quantile(0.5), 0.0);
  EXPECT_EQ(jfd3_ros::format_summary(w.summary()), "no samples yet");
}

TEST(LatencyStats, NearestRankQuantiles) {
  RollingWindow w(100);
  for (int i = 100; i >= 1; --i) w.add(i);  // 1..100, inserted out of order
  // ceil(q * n)-th smallest: p50 = 50th, p95 = 95th.
  EXPECT_EQ(w.quantile(0.50), 50);
  EXPECT_EQ(w.quantile(0.95), 95);
  EXPECT_EQ(w.quantile(0.0), 1);
  EXPECT_EQ(w.quantile(1.0), 100);
  const jfd3_ros::WindowSummary s = w.summary();
  EXPECT_EQ(s.count, 100u);
  EXPECT_EQ(s.max, 100);
  RollingWindow small(10);
  for (double v : {3.0, 1.0, 2.0}) small.add(v);
  EXPECT_EQ(small.quantile(0.5), 2.0);   // ceil(1.5) = 2nd of {1, 2, 3}
  EXPECT_EQ(small.quantile(0.95), 3.0);  // ceil(2.85) = 3rd
}

TEST(LatencyStats, OldestSamplesLeaveTheWindow) {
  RollingWindow w(4);
  for (double v : {100.0, 1.0, 2.0, 3.0, 4.0}) w.add(v);  // 100 is evicted
  EXPECT_EQ(w.size(), 4u);
  EXPECT_EQ(w.summary().max, 4.0);
  w.set_capacity(2);  // keeps the newest two: 3, 4
  EXPECT_EQ(w.size(), 2u);
  EXPECT_EQ(w.quantile(0.0), 3.0);
  w.add(10);  // evicts 3
  EXPECT_EQ(w.quantile(0.0), 4.0);
  EXPECT_EQ(w.summary().max, 10.0);
  w.clear();
  EXPECT_EQ(w.size(), 0u);
}

TEST(LatencyStats, FormatsOneLine) {
  RollingWindow w(10);
  w.add(12.34);
  EXPECT_EQ(jfd3_ros::format_summary(w.summary()), "p50 12.3 / p95 12.3 / max 12.3 ms (n=1)");
}

}  // namespace

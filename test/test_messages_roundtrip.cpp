// rostest: jfd3_ros/DetectionArray survives serialization through another process unchanged.
#include <gtest/gtest.h>
#include <ros/ros.h>

#include <jfd3_ros/DetectionArray.h>

namespace {

jfd3_ros::DetectionArray make_array() {
  jfd3_ros::DetectionArray msg;
  msg.header.stamp = ros::Time(1234, 567890);
  msg.header.frame_id = "ir_camera_optical";
  msg.header.seq = 42;
  msg.image_width = 640;
  msg.image_height = 512;
  msg.bearing_frame = "gimbal_base";
  msg.bearing_source = "target";
  for (int i = 0; i < 3; ++i) {
    jfd3_ros::Detection d;
    d.x_min = 10.5f + i;
    d.y_min = 20.25f;
    d.x_max = 30.0f + 2 * i;
    d.y_max = 40.0f;
    d.score = 0.9f - 0.1f * i;
    d.class_id = i;
    d.class_name = i == 0 ? "drone" : "bird";
    d.has_bearing = true;
    d.bearing.x = 0.6;
    d.bearing.y = -0.8 * i;
    d.bearing.z = 0.0;
    d.azimuth = -0.9f * i;
    d.elevation = 0.1f;
    msg.detections.push_back(d);
  }
  msg.preprocess_ms = 1.5f;
  msg.decoder_ms = 7.25f;
  msg.processing_ms = 33.0f;
  msg.stamp_to_publish_ms = 40.0f;
  msg.frames_dropped = 7;
  return msg;
}

TEST(MessagesRoundtrip, DetectionArrayThroughRelay) {
  ros::NodeHandle nh;
  jfd3_ros::DetectionArray::ConstPtr received;
  auto sub = nh.subscribe<jfd3_ros::DetectionArray>(
      "detections_out", 1, [&](const jfd3_ros::DetectionArray::ConstPtr& m) { received = m; });
  auto pub = nh.advertise<jfd3_ros::DetectionArray>("detections_in", 1, /*latch=*/true);
  const jfd3_ros::DetectionArray sent = make_array();
  pub.publish(sent);

  // Wait on the condition (the relay subscribes lazily), not on a fixed sleep.
  const ros::WallTime deadline = ros::WallTime::now() + ros::WallDuration(30.0);
  while (!received && ros::ok() && ros::WallTime::now() < deadline) {
    ros::spinOnce();
    ros::WallDuration(0.01).sleep();
  }
  ASSERT_TRUE(received) << "no DetectionArray came back through topic_tools/relay in 30 s";
  EXPECT_EQ(received->header.stamp, sent.header.stamp);
  EXPECT_EQ(received->header.frame_id, sent.header.frame_id);
  EXPECT_EQ(received->image_width, 640u);
  EXPECT_EQ(received->image_height, 512u);
  EXPECT_EQ(received->bearing_frame, "gimbal_base");
  EXPECT_EQ(received->bearing_source, "target");
  ASSERT_EQ(received->detections.size(), sent.detections.size());
  for (std::size_t i = 0; i < sent.detections.size(); ++i) {
    const auto& a = sent.detections[i];
    const auto& b = received->detections[i];
    EXPECT_EQ(a.x_min, b.x_min);
    EXPECT_EQ(a.y_max, b.y_max);
    EXPECT_EQ(a.score, b.score);
    EXPECT_EQ(a.class_id, b.class_id);
    EXPECT_EQ(a.class_name, b.class_name);
    EXPECT_EQ(a.has_bearing, b.has_bearing);
    EXPECT_EQ(a.bearing.y, b.bearing.y);
    EXPECT_EQ(a.azimuth, b.azimuth);
  }
  EXPECT_EQ(received->decoder_ms, 7.25f);
  EXPECT_EQ(received->frames_dropped, 7u);
}

}  // namespace

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  ros::init(argc, argv, "test_messages_roundtrip");
  return RUN_ALL_TESTS();
}

<!-- The detector over a recorded bag, on the bag's clock (docs/ros.md).

     roslaunch jfd3_ros bag.launch bag:=/path/to/flight.bag model:=/path/to/jfd3_n.safetensors rviz:=true
     roslaunch jfd3_ros bag.launch bag:=... rate:=0.5 start:=12 loop:=true target_frame:=base_link

     The bag must hold raw sensor_msgs/Image (Debian packages no compressed image transport) and
     ideally the camera_info beside it; jfd3_make_bag writes such bags from video or images. -->
<launch>
  <!-- Before any node starts: every node then takes its time from the bag's /clock. -->
  <param name="/use_sim_time" value="true"/>

  <arg name="bag"/>                       <!-- the bag file (required) -->
  <arg name="rate" default="1.0"/>        <!-- playback speed factor -->
  <arg name="start" default="0.0"/>       <!-- seconds into the bag to start at -->
  <arg name="loop" default="false"/>
  <!-- Seconds rosbag waits after advertising, so the detector (model loading) subscribes first. -->
  <arg name="delay" default="3.0"/>
  <arg name="required" default="false"/>  <!-- end the whole launch when playback ends -->
  <arg name="quiet" default="false"/>     <!-- no rosbag progress line on the console -->
  <arg name="rviz" default="false"/>      <!-- rviz with rviz/detector.rviz -->

  <!-- Passed to detector.launch; camera/image must match the bag's topics. -->
  <arg name="camera" default="camera"/>
  <arg name="image" default="image_raw"/>
  <arg name="model" default="$(find jfd3_ros)/models/jfd3_n.safetensors"/>
  <arg name="config" default="$(find jfd3_ros)/config/detector.yaml"/>
  <arg name="params" default="{}"/>
  <arg name="target_frame" default=""/>
  <arg name="manager" default=""/>
  <arg name="launch_prefix" default=""/>

  <!-- $(eval) must be a whole attribute, hence the helper args -->
  <arg name="loop_flag" value="$(eval '--loop' if arg('loop') else '')"/>
  <arg name="quiet_flag" value="$(eval '--quiet' if arg('quiet') else '')"/>
  <node pkg="rosbag" type="play" name="player" output="screen" required="$(arg required)"
        args="--clock -r $(arg rate) -s $(arg start) -d $(arg delay) $(arg loop_flag) $(arg quiet_flag) $(arg bag)"/>

  <include file="$(find jfd3_ros)/launch/detector.launch">
    <arg name="camera" value="$(arg camera)"/>
    <arg name="image" value="$(arg image)"/>
    <arg name="model" value="$(arg model)"/>
    <arg name="config" value="$(arg config)"/>
    <arg name="params" value="$(arg params)"/>
    <arg name="target_frame" value="$(arg target_frame)"/>
    <arg name="manager" value="$(arg manager)"/>
    <arg name="launch_prefix" value="$(arg launch_prefix)"/>
  </include>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz"
        args="-d $(find jfd3_ros)/rviz/detector.rviz"/>
</launch>

<!-- Headless demo: the detector over the bundled IR sequence, one line per frame and a summary.

     roslaunch jfd3_ros demo.launch                          (uses models/jfd3_n.safetensors)
     roslaunch jfd3_ros demo.launch model:=/path/to/model.safetensors

     The bag (every 5th frame of test/fixtures/IR_DRONE_025.mp4, a CC0 clip, at 6 Hz, with
     camera_info and a static base_link -> camera transform) is written by the build into the
     devel space. detection_monitor prints the lines and the summary, then ends the launch; when
     the model file is missing it says what to pass instead. -->
<launch>
  <arg name="model" default="$(find jfd3_ros)/models/jfd3_n.safetensors"/>
  <arg name="bag" default="$(find jfd3_ros)/demo/ir_drone_025.bag"/>
  <arg name="rate" default="1.0"/>
  <arg name="threads" default="2"/>
  <arg name="score_threshold" default="0.3"/>

  <include file="$(find jfd3_ros)/launch/bag.launch">
    <arg name="bag" value="$(arg bag)"/>
    <arg name="rate" value="$(arg rate)"/>
    <arg name="quiet" value="true"/>
    <arg name="camera" value="camera"/>
    <arg name="image" value="image_raw"/>
    <arg name="model" value="$(arg model)"/>
    <arg name="target_frame" value="base_link"/>
    <arg name="params" value="{threads: $(arg threads), score_threshold: $(arg score_threshold)}"/>
  </include>

  <node ns="camera" pkg="jfd3_ros" type="detection_monitor" name="demo_monitor" output="screen"
        required="true">
    <param name="model" value="$(arg model)"/>
    <remap from="image" to="image_raw"/>
  </node>
</launch>

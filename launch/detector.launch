<!-- The JFD3 detector on one camera (docs/ros.md).

     roslaunch jfd3_ros detector.launch camera:=thermal image:=image_raw model:=/path/to/jfd3_n.safetensors
     roslaunch jfd3_ros detector.launch manager:=/thermal/manager ...   (inside an existing manager)

     Everything lives in the camera's namespace: the detector reads <camera>/<image> and the
     camera_info beside it, and publishes <camera>/detections, detection_image, markers. -->
<launch>
  <arg name="camera" default="camera"/>   <!-- namespace of the camera (topics and the node) -->
  <arg name="image" default="image_raw"/> <!-- image topic, relative to the camera namespace -->
  <arg name="model" default="$(find jfd3_ros)/models/jfd3_n.safetensors"/>
  <arg name="config" default="$(find jfd3_ros)/config/detector.yaml"/>
  <!-- Extra parameters as inline YAML, applied over the config, e.g. params:="{threads: 4}" -->
  <arg name="params" default="{}"/>
  <arg name="target_frame" default=""/>   <!-- bearings frame (e.g. base_link); empty = camera -->
  <arg name="name" default="detector"/>
  <!-- Empty: a standalone node (rosrun jfd3_ros detector). Else the nodelet manager to load
       into, e.g. /camera/manager (a relative name resolves in the camera namespace). -->
  <arg name="manager" default=""/>
  <arg name="respawn" default="false"/>
  <arg name="launch_prefix" default=""/>  <!-- e.g. "gdb -ex run -args" or "valgrind" -->
  <!-- Without respawn, a nodelet whose manager dies is not kept bonded (image_proc's rule). -->
  <arg name="bond" default="$(eval '' if arg('respawn') else '--no-bond')"/>

  <group ns="$(arg camera)">
    <node if="$(eval arg('manager') == '')" pkg="jfd3_ros" type="detector" name="$(arg name)"
          output="screen" respawn="$(arg respawn)" launch-prefix="$(arg launch_prefix)">
      <rosparam command="load" file="$(arg config)"/>
      <rosparam subst_value="true">$(arg params)</rosparam>
      <param name="model" value="$(arg model)"/>
      <param name="target_frame" value="$(arg target_frame)"/>
      <remap from="image" to="$(arg image)"/>
    </node>

    <node unless="$(eval arg('manager') == '')" pkg="nodelet" type="nodelet" name="$(arg name)"
          args="load jfd3_ros/Detector $(arg manager) $(arg bond)"
          output="screen" respawn="$(arg respawn)" launch-prefix="$(arg launch_prefix)">
      <rosparam command="load" file="$(arg config)"/>
      <rosparam subst_value="true">$(arg params)</rosparam>
      <param name="model" value="$(arg model)"/>
      <param name="target_frame" value="$(arg target_frame)"/>
      <remap from="image" to="$(arg image)"/>
    </node>
  </group>
</launch>

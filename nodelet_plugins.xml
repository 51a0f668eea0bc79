<library path="lib/libjfd3_ros_nodelet">
  <class name="jfd3_ros/Detector" type="jfd3_ros::DetectorNodelet" base_class_type="nodelet::Nodelet">
    <description>
      The JFD3 infrared UAV detector on an image stream: image (+ camera_info) in; detections
      (jfd3_ros/DetectionArray, one per processed frame), detection_image, markers and
      /diagnostics out. Latest-frame processing on a worker thread; bearings through tf2.
    </description>
  </class>
</library>

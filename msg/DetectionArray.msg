# All detections of one processed frame. Published for every processed frame, empty or not.

# The input image's header, unchanged: stamp = the camera's capture stamp, frame_id = the
# camera's frame. Never re-stamped with the current time.
std_msgs/Header header

uint32 image_width     # width of the image as received [px]
uint32 image_height    # height of the image as received [px]

# The frame the bearings of the detections are expressed in (empty when bearing_source is
# "none"), and why: "target" (the requested target frame), "camera" (the optical frame, because no
# target frame is set or its transform was missing at the stamp) or "none" (no calibrated
# camera_info). On a frame without detections the transform is not waited for, so the source
# says only whether it was available at once.
string bearing_frame
string bearing_source

Detection[] detections  # sorted by descending score

# Timing of this frame [ms]. Stage times are wall-clock times measured by the detector.
float32 preprocess_ms
float32 fdd_ms          # feature-domain deblurring (MIMO-UNet)
float32 stem_fsgm_ms    # backbone stem + frequency structure guidance
float32 backbone_ms     # HGNetv2 stages 0-3
float32 encoder_ms      # hybrid encoder
float32 decoder_ms      # D-FINE decoder incl. query selection
float32 postprocess_ms
float32 processing_ms   # sum of the stages above
float32 queue_wait_ms   # from the frame's arrival in the callback to the start of processing
float32 stamp_to_publish_ms  # from header.stamp to the publication of this message
uint32 frames_dropped   # frames replaced in the latest-frame slot before processing, since start

# One detected target in one image.
#
# The box is in pixel coordinates of the image as it was received on the input topic (before any
# telemetry-row crop, resize or letterbox the detector applied internally): x grows to the right,
# y grows down, the image spans [0, width] x [0, height] (COCO convention, pixel centres at +0.5).

float32 x_min          # left edge [px]
float32 y_min          # top edge [px]
float32 x_max          # right edge [px]
float32 y_max          # bottom edge [px]
float32 score          # detector confidence in [0, 1] (sigmoid of the class logit)
int32 class_id         # index into the model's class list (0-based)
string class_name      # the model's name for class_id, e.g. "drone"

# Bearing of the box centre. Valid only when has_bearing is true, which needs camera_info for the
# image. The unit vector is expressed in DetectionArray.bearing_frame: the target frame when its
# transform was available at the image stamp, else the camera's optical frame.
bool has_bearing
geometry_msgs/Vector3 bearing   # unit vector from the camera centre towards the box centre
float32 azimuth        # [rad] atan2(y, x) of the bearing in bearing_frame (x forward, y left: positive = left)
float32 elevation      # [rad] atan2(z, hypot(x, y)) of the bearing in bearing_frame (positive = up)
# In the optical frame (bearing_source "camera": z forward, x right, y down) both angles are taken
# after mapping its axes onto forward/left/up (forward = +z, left = -x, up = -y), so they keep
# their meaning: positive azimuth = left of the optical axis, positive elevation = above it.
